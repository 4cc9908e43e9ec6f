"""How a step's action enters the predictor (`fit --action-form`), a registry like the guidance forms.
Each form takes the step's embedded action a_t (the predictor's `action_proj`, shared by all forms, so
an "add" checkpoint's weights are named as before) and sees only its own step's action: frame-causal
attention keeps what step t reads to actions <= t, whatever the form.

  add     a_t added to each of step t's P tokens (the default; what every earlier run did)
  token   one action token per step, before the step's P patch tokens (V-JEPA 2-AC's): attention reads
          it like a patch; rotary position (t, 0, 0), a learned type vector tells it from patch (0, 0)
  adaln   every block's LayerNorms modulated per step by a_t (DiT's adaLN-Zero: shift, scale and gate
          from zero-initialised linears, so the untrained model ignores the actions)

A new form is a subclass with a `name` and one `register` line.
"""

from __future__ import annotations

import torch
from torch import nn

from thinkjepa_cache.infra.errors import UserError


class ActionForm(nn.Module):
    """Injects embedded actions a [B, steps, D] into the tokens x [B, steps*P, D]."""

    name = ""
    extra_tokens = 0  # tokens it adds to each step

    def __init__(self, dim: int, depth: int):
        super().__init__()

    def inject(self, x: torch.Tensor, a: torch.Tensor, p: int) -> torch.Tensor:
        return x

    def modulation(self, i: int, a: torch.Tensor, p: int) -> tuple | None:
        """Block i's (shift1, scale1, gate1, shift2, scale2, gate2), each [B, N, D], or None."""
        return None

    def strip(self, x: torch.Tensor, steps: int, p: int) -> torch.Tensor:
        """The patch tokens [B, steps*P, D] of x, the form's own tokens dropped."""
        return x


class AddActions(ActionForm):
    name = "add"

    def inject(self, x, a, p):
        return x + a.repeat_interleave(p, dim=1)  # [B, steps*P, D]


class ActionTokens(ActionForm):
    name = "token"
    extra_tokens = 1

    def __init__(self, dim: int, depth: int):
        super().__init__(dim, depth)
        self.kind = nn.Parameter(torch.zeros(1, 1, 1, dim))
        nn.init.trunc_normal_(self.kind, std=0.02)

    def inject(self, x, a, p):
        b, steps, d = a.shape
        patches = x.reshape(b, steps, p, d)
        return torch.cat([a[:, :, None] + self.kind, patches], dim=2).reshape(b, steps * (p + 1), d)  # [B, steps*(P+1), D]

    def strip(self, x, steps, p):
        b, _, d = x.shape
        return x.reshape(b, steps, p + 1, d)[:, :, 1:].reshape(b, steps * p, d)


class ActionAdaLN(ActionForm):
    name = "adaln"

    def __init__(self, dim: int, depth: int):
        super().__init__(dim, depth)
        self.mods = nn.ModuleList(nn.Linear(dim, 6 * dim) for _ in range(depth))
        for m in self.mods:  # adaLN-Zero: no modulation until trained
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def modulation(self, i, a, p):
        m = self.mods[i](nn.functional.silu(a)).repeat_interleave(p, dim=1)  # [B, steps*P, 6D]
        return tuple(m.chunk(6, dim=-1))


ACTION_FORMS: dict[str, type[ActionForm]] = {}


def register(form: type[ActionForm]) -> type[ActionForm]:
    if not (isinstance(form, type) and issubclass(form, ActionForm) and form.name):
        raise TypeError(f"register() takes an ActionForm subclass with a name, got {form!r}")
    if form.name in ACTION_FORMS and ACTION_FORMS[form.name] is not form:
        raise ValueError(f"action form {form.name!r} is already registered ({ACTION_FORMS[form.name].__qualname__})")
    ACTION_FORMS[form.name] = form
    return form


for _form in (AddActions, ActionTokens, ActionAdaLN):
    register(_form)


def action_form(name: str, dim: int, depth: int) -> ActionForm:
    if name not in ACTION_FORMS:
        raise UserError(f"--action-form must be one of {', '.join(ACTION_FORMS)}, got {name!r}")
    return ACTION_FORMS[name](dim, depth)
