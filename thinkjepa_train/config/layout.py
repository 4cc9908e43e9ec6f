"""The shapes a model is built for: read from a store and the run config by data.StoreData, saved in
every checkpoint, and all that the models need to know of the data."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Layout:
    """Shapes of what the model sees, from the store and the config."""

    past_steps: int  # latent steps of context
    future_steps: int  # latent steps per predicted block
    stored_future_steps: int
    patches: int
    grid: tuple[int, int]
    dim: int  # V-JEPA latent width D
    frames_per_step: int  # dense frames per latent step (the tubelet)
    vlm_layers: tuple[int, ...]  # selected stored layer numbers
    vlm_dim: int
    enc_tokens: int
    ar_tokens: int
    joints: int = 0
    action_dim: int = 0  # per latent step (frames_per_step x per-frame action)
    task_dims: tuple[int, ...] = ()  # sizes a task's head needs beyond these (Task.layout_fields), e.g. its target's shape

    def to_dict(self) -> dict:
        """As saved in checkpoints; task_dims only when a task sets it (so older runs' layouts still match)."""
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}
        if not self.task_dims:
            del out["task_dims"]
        return out
