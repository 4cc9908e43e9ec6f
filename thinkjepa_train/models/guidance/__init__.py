"""VLM guidance for the predictor, by name (--conditioning): film, adaln, xattn, and forms of your own
(none = no conditioner). A form is one module: a GuidanceForm subclass registered here with `register`.

Every VLM stream (enc = prefill, ar = generated thinking tokens) and layer goes through a bias-free
Linear(Dc -> dim): one shared by the streams (adapters "shared", ours) or one per stream ("separate",
the release's). film and adaln use per-layer token means: with both streams the signature is
[o, n, |o-n|, o*n] (o = enc, n = ar), else the stream alone (signature "streams"), or always the four
parts with a missing stream as zeros (signature "four", the release's: [o, 0, |o|, 0]). Predictor block
i reads VLM level round(i (L-1) / (depth-1)) of the L selected layers (layer_map "pyramid"), so every
block is conditioned even with one layer; layer_map "index" (release v1): block i reads level i, and
blocks past the last level get the zero signature (a learned constant). Guidance is per sample: nothing
here mixes samples of a batch (the v1 batch mean is the world model's explicit option).

Two initialisations (`guidance_init`), both an identity at step 0 (docs/train.md, "Guidance"):
  zero       the layer that outputs gamma/beta (film), the adaLN modulation or the cross-attention
             output is zero-initialised and ungated: its weights get a gradient at step 0.
  tanh-gate  the public release's form: a normally initialised MLP scaled by tanh(g_i), g_i = 0 at
             init; only g_i gets a gradient at step 0, so guidance opens as slowly as g_i grows.
"""

from __future__ import annotations

from thinkjepa_cache.infra.errors import UserError

from .adaln import AdaLN
from .base import LAYER_MAPS, BlockGuidance, GuidanceForm, Signature, block_level, pyramid_level, zero_linear
from .film import FiLM
from .xattn import XAttnContext

NONE = "none"  # no conditioner: the V-JEPA predictor baseline
_FORMS: dict[str, type[GuidanceForm]] = {}


def register(form: type[GuidanceForm]) -> type[GuidanceForm]:
    """Add a guidance form (a GuidanceForm subclass with a name); a name taken by another form is refused."""
    if not (isinstance(form, type) and issubclass(form, GuidanceForm)) or not form.name or form.name == NONE:
        raise TypeError(f"register() takes a GuidanceForm subclass with a name other than {NONE!r}, got {form!r}")
    have = _FORMS.get(form.name)
    if have is not None and have is not form:
        raise ValueError(f"guidance form {form.name!r} is already registered ({have.__qualname__})")
    _FORMS[form.name] = form
    return form


def conditioning_names() -> list[str]:
    """What --conditioning accepts: the registered forms, then none."""
    return [*_FORMS, NONE]


def guidance_form(cfg) -> type[GuidanceForm] | None:
    """The form a config's --conditioning names, or None (none)."""
    return None if cfg.conditioning == NONE else _FORMS[cfg.conditioning]


def check_conditioning(cfg) -> None:
    """Refuse an unknown --conditioning and options the chosen form does not have (UserErrors)."""
    if cfg.conditioning not in conditioning_names():
        raise UserError(f"--conditioning must be one of {', '.join(conditioning_names())}, got {cfg.conditioning!r}")
    form = guidance_form(cfg)
    if cfg.guidance_batch_mean and form is not None and not form.batch_mean:
        raise UserError(f"--guidance-batch-mean averages per-layer means (film, adaln); it does not apply to "
                        f"--conditioning {cfg.conditioning}")


def reads_tokens(cfg) -> bool:
    """Whether the guidance reads the VLM's tokens rather than their per-layer means."""
    form = guidance_form(cfg)
    return form is not None and form.reads == "tokens"


def make_conditioner(cfg, vlm_dim: int, dim: int, depth: int, hidden: int, levels: int) -> GuidanceForm | None:
    """The conditioner of cfg.conditioning, or None."""
    form = guidance_form(cfg)
    return None if form is None else form.build(cfg, vlm_dim, dim, depth, hidden, levels)


for _form in (FiLM, XAttnContext, AdaLN):
    register(_form)

__all__ = ["LAYER_MAPS", "NONE", "AdaLN", "BlockGuidance", "FiLM", "GuidanceForm", "Signature", "XAttnContext",
           "block_level", "check_conditioning", "conditioning_names", "guidance_form", "make_conditioner",
           "pyramid_level", "reads_tokens", "register", "zero_linear"]
