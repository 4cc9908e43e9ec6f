"""The run config's sections and the registries that own its names (docs/architecture.md): settings given
in sections read as the same config as flat ones, a misplaced one is refused naming its section; a guidance
form of your own is one class registered by name, built into the world model and read by its predictor."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_train.config.settings import SECTIONS, TrainConfig
from thinkjepa_train.models.guidance import (BlockGuidance, GuidanceForm, Signature, block_level, check_conditioning,
                                             conditioning_names, register)
from thinkjepa_train.world.model import WorldModel, check_registered
from trainutil import SMALL, batch_for, layout

pytestmark = pytest.mark.unit


def test_every_setting_is_in_exactly_one_section():
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    placed = [n for section in SECTIONS.values() for n in section]
    assert sorted(placed) == sorted(names) and len(placed) == len(set(placed))


def test_a_sectioned_file_reads_as_its_flat_form_and_a_misplaced_setting_is_refused(tmp_path):
    flat, sectioned = tmp_path / "flat.toml", tmp_path / "sectioned.toml"
    flat.write_text('conditioning = "adaln"\nlr = 0.001\nmodel = "vlm-only"\nschedule = "step"\n')
    sectioned.write_text('[guidance]\nconditioning = "adaln"\n[optimisation]\nlr = 0.001\n[model]\nmodel = "vlm-only"\n'
                         '[schedule]\nschedule = "step"\n')
    assert TrainConfig.from_file(sectioned) == TrainConfig.from_file(flat) == {
        "conditioning": "adaln", "lr": 0.001, "model": "vlm-only", "schedule": "step"}
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[guidance]\nlr = 0.001\n')
    with pytest.raises(UserError, match=r"\[guidance\] has no setting 'lr' \(it belongs in \[optimisation\]\)"):
        TrainConfig.from_file(wrong)
    twice = tmp_path / "twice.toml"
    twice.write_text('lr = 0.1\n[optimisation]\nlr = 0.001\n')
    with pytest.raises(UserError, match="'lr' is given twice"):
        TrainConfig.from_file(twice)


def test_a_run_config_json_loads_flat_or_sectioned(tmp_path):
    cfg = TrainConfig(lr=3e-4, conditioning="xattn", epochs=7)
    for name, body in (("flat", cfg.to_dict()), ("sectioned", cfg.to_sections())):
        (tmp_path / f"{name}.json").write_text(json.dumps({"config": body}))
        assert TrainConfig(**TrainConfig.from_file(tmp_path / f"{name}.json")) == cfg
    assert json.loads(str(cfg))["guidance"]["conditioning"] == "xattn"  # print(cfg): by section


def test_the_shipped_profiles_are_sectioned():
    from thinkjepa_cache.infra.toml_check import read_toml
    from thinkjepa_train.config.settings import resolve_profile

    for name in ("release-v1", "release-v2"):
        raw = read_toml(resolve_profile(name))
        assert set(raw) <= set(SECTIONS) and all(isinstance(v, dict) for v in raw.values()), name
        assert TrainConfig.from_file(name)["guidance_init"] == "tanh-gate"


def test_the_registries_check_their_names():
    check_registered(TrainConfig())
    with pytest.raises(UserError, match="--conditioning must be one of film, xattn, adaln, none, got 'films'"):
        check_conditioning(TrainConfig(conditioning="films"))
    with pytest.raises(UserError, match="does not apply to --conditioning xattn"):
        check_conditioning(TrainConfig(conditioning="xattn", guidance_batch_mean=True))
    with pytest.raises(UserError, match="--task must be one of"):
        check_registered(TrainConfig(task="nope"))


class Shift(GuidanceForm):
    """A guidance form of one's own: each block's tokens shifted by a projection of its level's signature
    (FiLM's beta alone), through the predictor's existing FiLM hook."""

    name = "shift"

    def __init__(self, vlm_dim, dim, depth, sources, levels):
        super().__init__()
        self.sig, self.depth, self.levels = Signature(vlm_dim, dim, sources), depth, levels
        self.out = torch.nn.Linear(self.sig.out_dim, dim)

    @classmethod
    def build(cls, cfg, vlm_dim, dim, depth, hidden, levels):
        return cls(vlm_dim, dim, depth, cfg.sources, levels)

    def forward(self, batch):
        sig = self.sig(batch)  # [B, L, S]
        per_block = []
        for i in range(self.depth):
            beta = self.out(self.sig.at(sig, block_level(i, self.depth, self.levels)))  # [B, dim]
            per_block.append((torch.zeros_like(beta), beta, None))
        return BlockGuidance("film", None, self.depth, self.levels, per_block=per_block)


def test_a_guidance_form_of_ones_own_is_one_class_registered_by_name(monkeypatch):
    from thinkjepa_train.models import guidance

    monkeypatch.setattr(guidance, "_FORMS", dict(guidance._FORMS))  # registered for this test only
    register(Shift)
    assert "shift" in conditioning_names()
    with pytest.raises(ValueError, match="already registered"):
        register(type("Other", (Shift,), {"name": "film"}))
    lay = layout()
    torch.manual_seed(0)
    model = WorldModel(check_registered(TrainConfig(conditioning="shift", **SMALL)), lay, "contact").eval()
    assert isinstance(model.conditioner, Shift)
    batch = batch_for(lay)
    other = {**batch, "enc_mean": batch["enc_mean"].flip(0), "ar_mean": batch["ar_mean"].flip(0)}
    with torch.no_grad():
        own, swapped = model(batch)["future_hat"], model(other)["future_hat"]
    assert not torch.allclose(own, swapped)  # the VLM features reach the predictor through the new form
