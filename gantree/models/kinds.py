"""The dynamics model kinds by name: what training, loading, experiments and the report reach them through.

Adding a model kind is one module and one line in :data:`MODEL_KINDS`. The module defines the kind's
config dataclass (named in the entry; a checkpoint stores it as a dict under ``model.generator``) with
a ``to_dict()``, and

- ``build(cfg) -> nn.Module``: the generator, ``forward(frames [B, i*C, H, W] in [-1, 1], actions
  int64 [B, j]) -> [Y_1, ..., Y_N]`` (the prediction at each scale, coarse to fine; one for a
  single-scale net) and ``sizes_for(height, width)``, the size of each Y_k;
- ``config_for(preset: str, **shape) -> config``: the sizes ``gantree train-model --preset`` gives it,
  with ``shape`` the dataset's frame_height, frame_width, channels, num_actions and the run's history
  and action_history; ``ValueError`` where they do not fit.

Adversarial kinds train against the multi-scale discriminator of :mod:`gantree.models.multiscale`,
which reads the generator config's ``scales``. This module imports neither torch nor the networks
(each is imported when first used), so the CLI can list the kinds and start fast.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Literal

from ..errors import UsageError

SHUFFLED = " (shuffled actions)"
"""What a model's name gets in eval-model's results when it is scored under another window's actions."""

BUILT_IN_DYNAMICS = ("copy", "oracle")
"""The names a ``--dynamics`` option takes besides a checkpoint: copy-last-frame and the live emulator."""


def refuse_bf16_without_learned(bf16: bool | None, dynamics: list[Any], problem: str) -> None:
    """UsageError ``--bf16 sets a learned model's precision; {problem}`` where ``bf16`` is given and every
    name of ``dynamics`` is built in (none is a learned model whose precision it could set)."""
    if bf16 is not None and all(str(name) in BUILT_IN_DYNAMICS for name in dynamics):
        raise UsageError(f"--bf16 sets a learned model's precision; {problem}")


@dataclass(frozen=True)
class ModelKind:
    """One registered kind of dynamics model."""

    module: str
    """The module (dotted path) with the kind's config class, ``build(cfg)`` and ``config_for(preset, **shape)``."""
    config: str
    """The name of the kind's config dataclass in :attr:`module`."""
    description: str
    """One line for help texts and reports."""
    adversarial: bool
    """Trained against the multi-scale discriminator (eq. 2 and 3 of the paper); else L2 (+GDL) only."""
    takes_actions: bool
    """Action-conditional: reads the last ``action_history`` actions (else it is built with none)."""
    crops: bool = True
    """Fully convolutional: trains on random crops (``--crop``) and predicts at any frame size."""

    def _module(self) -> Any:
        return importlib.import_module(self.module)

    def config_class(self) -> type:
        """The kind's config dataclass."""
        return getattr(self._module(), self.config)

    def config_for(self, preset: str, **shape: int) -> Any:
        """The config ``train-model --preset preset`` builds for frames and histories ``shape``."""
        return self._module().config_for(preset, **shape)

    def build(self, cfg: Any) -> Any:
        """The untrained generator of config ``cfg`` (a config object or its ``to_dict()``)."""
        if isinstance(cfg, dict):
            cfg = self.config_class()(**cfg)
        return self._module().build(cfg)


MODEL_KINDS: dict[str, ModelKind] = {
    "gan": ModelKind("gantree.models.multiscale", "GeneratorConfig",
                     "action-conditional multi-scale GAN (the paper's \u201caction\u201d network)",
                     adversarial=True, takes_actions=True),
    "mathieu": ModelKind("gantree.models.multiscale", "GeneratorConfig",
                         "the same generator without action input, after Mathieu et al. 2016 "
                         "(the paper's \u201cnon-action\u201d)", adversarial=True, takes_actions=False),
    "l2": ModelKind("gantree.models.multiscale", "GeneratorConfig",
                    "the GAN's generator without the adversarial loss (L2, + GDL from --gdl-start)", adversarial=False, takes_actions=True),
    "oh": ModelKind("gantree.models.oh2015", "OhConfig",
                    "Oh et al. 2015 encoder, multiplicative action transform, decoder (L2, + GDL from --gdl-start)",
                    adversarial=False, takes_actions=True, crops=False),
}
"""Name -> :class:`ModelKind` (config class, builder module, discriminator or not, actions or not, description)."""

ModelKindName = Literal[tuple(MODEL_KINDS)]  # type: ignore[valid-type]
"""The names of :data:`MODEL_KINDS`, as the type of every ``--model`` option."""


def model_kind(name: str) -> ModelKind:
    """The entry of model kind ``name``, or a one-line UsageError."""
    entry = MODEL_KINDS.get(name)
    if entry is None:
        choices = ", ".join(repr(n) for n in MODEL_KINDS)
        raise UsageError(f"unknown model kind {name!r}; choose one of {choices}")
    return entry
