"""Model kinds (thinkjepa_train/models/kinds.py) are a registry like tasks and guidance forms: each kind says
what it is made of, and nothing outside its module branches on the kind's name."""

from __future__ import annotations

import re

import pytest

from conftest import REPO
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.models import kinds
from thinkjepa_train.world.model import WorldModel
from trainutil import SMALL, batch_for, layout

pytestmark = pytest.mark.unit


class MeanCopy(kinds.Persistence):
    """A kind of one's own: "the context's mean persists"."""

    name = "mean-copy"

    def predict_block(self, world, past, steps, guidance, actions=None):
        return past.mean(1, keepdim=True).expand(-1, steps, -1, -1)


def test_the_paper_kinds_are_registered_and_say_what_they_are_made_of():
    assert kinds.kind_names()[:4] == ["jepa", "vlm-only", "vlm-mlp", "persistence"]
    lay = layout(stored_future_steps=4, action_dim=3)
    for name, predictor, vlm in (("jepa", True, True), ("vlm-only", True, True), ("persistence", False, False)):
        m = WorldModel(TrainConfig(model=name, **SMALL).validate(), lay, "rollout")
        assert (m.predictor is not None, kinds.uses_vlm(m.cfg), m.predicts) == (predictor, vlm, True), name
    assert not kinds.uses_vlm(TrainConfig(conditioning="none"))
    with pytest.raises(Exception, match="--model must be one of jepa, vlm-only, vlm-mlp, persistence"):
        TrainConfig(model="lstm").validate()
    with pytest.raises(Exception, match="--predict-change needs --model jepa"):
        TrainConfig(model="persistence", predict_change=True).validate()


def test_a_kind_of_ones_own_is_validated_built_and_predicts_as_it_says(monkeypatch):
    monkeypatch.setattr(kinds, "_KINDS", dict(kinds._KINDS))
    kinds.register(MeanCopy)
    with pytest.raises(ValueError, match="already registered"):
        kinds.register(type("Other", (kinds.ModelKind,), {"name": "mean-copy"}))
    with pytest.raises(TypeError):
        kinds.register(object)
    cfg = TrainConfig(model="mean-copy", **SMALL).validate()
    lay = layout(stored_future_steps=4, action_dim=3)
    m = WorldModel(cfg, lay, "rollout")
    b = batch_for(lay)
    out = m.rollout(b, 2)["future_hat"]  # [B, 4, P, D]
    assert m.predictor is None and torch.allclose(out[:, :2], b["past"].mean(1, keepdim=True).expand(-1, 2, -1, -1))


def test_nothing_outside_the_kinds_module_branches_on_a_kinds_name():
    """A comparison of --model with a string anywhere else would be a kind's rule living outside its kind."""
    pattern = re.compile(r"\.model\s*(==|!=|in\b|not in\b)|model\"?\)?\s*==\s*\"(jepa|vlm-only|vlm-mlp|persistence)\"")
    found = [f"{f.relative_to(REPO)}:{k}: {line.strip()}" for f in sorted((REPO / "thinkjepa_train").rglob("*.py"))
             if f.name != "kinds.py" for k, line in enumerate(f.read_text().splitlines(), 1)
             if pattern.search(line) and "from_dict" not in line]
    assert found == [], "branches on the model kind outside models/kinds.py:\n" + "\n".join(found)


class OldJEPA(kinds.JEPA):
    """A kind of one's own written before predict_block took the planner's shared `prefix`."""

    name = "old-jepa"

    def predict_block(self, world, past, steps, guidance, actions=None):
        return world.predictor(past, steps, guidance, actions)


def test_a_kind_whose_predict_block_takes_no_prefix_is_given_none_and_still_rolls_out(monkeypatch):
    monkeypatch.setattr(kinds, "_KINDS", dict(kinds._KINDS))
    kinds.register(OldJEPA)
    lay = layout(stored_future_steps=4, action_dim=3, frames_per_step=1)
    b = batch_for(lay)
    old = WorldModel(TrainConfig(model="old-jepa", conditioning="none", **SMALL).validate(), lay, "rollout")
    assert old.shared_prefix(b, 1) is None  # the planner predicts its candidates' whole contexts
    assert old.recursive(b, 2, old.shared_prefix(b, 1))["future_hat"].shape == b["future"].shape
    new = WorldModel(TrainConfig(model="jepa", conditioning="none", **SMALL).validate(), lay, "rollout")
    assert new.shared_prefix({k: v[:1] for k, v in b.items()}, 1).steps == 1
