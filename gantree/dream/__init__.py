"""Dreaming: playing inside a learned model.

:mod:`gantree.dream.env` is the model as a Gymnasium env (``gantree.dream_env``);
:mod:`gantree.dream.compare` renders the real game and the dream side by side (``gantree dream``);
:mod:`gantree.dream.serve` is the page where a person plays inside the model (``gantree dream --serve``).
"""
