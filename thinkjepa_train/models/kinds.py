"""Model kinds, by name (--model): the guided predictor (jepa) and the paper's baselines, and kinds of
your own. A kind is one ModelKind subclass registered here with `register`; it says whether the model
has a latent predictor, whether it reads the VLM, what it sees of the V-JEPA latents, how it predicts a
block and which head it has, so nothing else in the package branches on the kind's name.

  jepa         the latent predictor over the V-JEPA latents, guided by the VLM (--conditioning).
  vlm-only     the paper's baseline: the same predictor, guidance and head with the V-JEPA input zeroed,
               so the VLM features are all it has; it has latent metrics and rolls out.
  vlm-mlp      an MLP on the VLM signature, no predictor and no latents.
  persistence  "nothing changes": the last observed step (or block) copied; nothing to train.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from thinkjepa_cache.infra.errors import UserError

if TYPE_CHECKING:  # no torch at import: the config and the CLI's parsing read the kinds
    import torch

    from ..config.settings import TrainConfig


class ModelKind:
    """What a kind of model is made of and how it predicts. Subclasses set the attributes and override
    what differs; the world model (world/model.py) asks its kind, never the kind's name."""

    name: str = ""
    has_predictor: bool = False  # a latent predictor, with guidance and the task's head on its latents
    predicts: bool = False  # it outputs future latents (a predictor, or a copy)
    sees_latents: bool = True  # False: the V-JEPA input is zeroed (the VLM is all the model has)
    vlm_head: bool = False  # the head reads the VLM signature, not latents
    changes: bool = False  # --predict-change applies (the predictor outputs the change from the last latent)

    def reads_vlm(self, cfg: TrainConfig) -> bool:
        """Whether a run of this kind reads the VLM features (so the data loads them)."""
        return self.vlm_head or (self.has_predictor and cfg.conditioning != "none")

    def check(self, cfg: TrainConfig) -> None:
        """Refuse the options this kind cannot have (UserErrors naming the flag)."""
        if cfg.predict_change and not self.changes:
            raise UserError(f"--predict-change needs --model jepa (a latent predictor over the V-JEPA latents), "
                            f"got {cfg.model!r}")

    def predict_block(self, world, past: torch.Tensor, steps: int, guidance, actions=None, prefix=None) -> torch.Tensor:
        """Next `steps` latents [B, steps, P, D] from the context [B, tp, P, D] (in the model's view);
        `prefix`: the predictor's Prefix of the context's first steps, shared by the batch."""
        out = world.predictor(past, steps, guidance, actions, prefix)  # [B, steps, P, D]
        return out + past[:, -1:] if world.cfg.predict_change else out

    def run_name(self, cfg: TrainConfig) -> str:
        """The default run folder's second word (fit without --out)."""
        return self.name


class JEPA(ModelKind):
    name, has_predictor, predicts, changes = "jepa", True, True, True

    def run_name(self, cfg: TrainConfig) -> str:
        return cfg.conditioning


class VLMOnly(ModelKind):
    name, has_predictor, predicts, sees_latents = "vlm-only", True, True, False

    def check(self, cfg: TrainConfig) -> None:
        super().check(cfg)
        if cfg.conditioning == "none":
            raise UserError("--model vlm-only reads the VLM only through guidance: pick --conditioning film, adaln or xattn")


class VLMMLP(ModelKind):
    name, vlm_head = "vlm-mlp", True


class Persistence(ModelKind):
    name, predicts = "persistence", True

    def predict_block(self, world, past, steps, guidance, actions=None, prefix=None):
        if world.task.blockwise and past.shape[1] >= steps:
            return past[:, -steps:]  # BAIR's persistence: copy the last observed block
        return past[:, -1:].expand(-1, steps, -1, -1)  # copy the last observed step


_KINDS: dict[str, ModelKind] = {}


def register(kind: type[ModelKind]) -> type[ModelKind]:
    """Add a model kind (a ModelKind subclass with a name); a name taken by another kind is refused."""
    if not (isinstance(kind, type) and issubclass(kind, ModelKind)) or not kind.name:
        raise TypeError(f"register() takes a ModelKind subclass with a name, got {kind!r}")
    have = _KINDS.get(kind.name)
    if have is not None and type(have) is not kind:
        raise ValueError(f"model kind {kind.name!r} is already registered ({type(have).__qualname__})")
    _KINDS[kind.name] = kind()
    return kind


def kind_names() -> list[str]:
    """What --model accepts."""
    return list(_KINDS)


def model_kind(cfg: TrainConfig) -> ModelKind:
    """The kind a config's --model names (cfg.validate() has refused an unknown one)."""
    try:
        return _KINDS[cfg.model]
    except KeyError:
        raise UserError(f"--model must be one of {', '.join(_KINDS)}, got {cfg.model!r}") from None


RENAMED = {"vlm-only": "vlm-mlp"}  # records saved before guidance_init called the MLP baseline vlm-only


def renamed_kind(saved: str) -> str:
    """The kind a record saved before guidance_init names by today's names."""
    return RENAMED.get(saved, saved)


def uses_vlm(cfg: TrainConfig) -> bool:
    """Whether a run reads the VLM features."""
    return model_kind(cfg).reads_vlm(cfg)


for _kind in (JEPA, VLMOnly, VLMMLP, Persistence):
    register(_kind)
