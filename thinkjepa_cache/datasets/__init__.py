"""Dataset adapters by name (the pipeline's dataset.adapter): the built-in ones, and plug-ins; and which
datasets `--dataset NAME` knows (the shipped pipelines, then the plug-ins').

A plug-in is a package that names its adapter class under the `thinkjepa.datasets` entry-point group
(`mine = my_package.adapter:MineAdapter`); the class's `pipeline_file` is its pipeline TOML, so
`--dataset mine` finds both (docs/datasets.md, "Your own adapter").
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..formats.pipeline import Pipeline, load_pipeline_file, pipeline_dir
from ..infra.errors import UserError
from .bair import BAIRAdapter
from .base import DatasetAdapter
from .egodex import EgoDexAdapter
from .egoexo4d import EgoExo4DAdapter
from .lerobot import LeRobotAdapter
from .physion import PhysionAdapter
from .videos import VideosAdapter

ADAPTERS: dict[str, type[DatasetAdapter]] = {"physion": PhysionAdapter, "egodex": EgoDexAdapter,
                                             "egoexo4d": EgoExo4DAdapter, "bair": BAIRAdapter, "videos": VideosAdapter,
                                             "lerobot": LeRobotAdapter}
GROUP = "thinkjepa.datasets"


@dataclass(frozen=True)
class PluginAdapter:
    """An adapter a plug-in registered: its class, where it comes from, and its pipeline file."""

    cls: type[DatasetAdapter]
    origin: str  # "<module:attr> (<distribution> <version>)"
    pipeline: Path


_plugins: dict[str, PluginAdapter] | None = None


def plugins() -> dict[str, PluginAdapter]:
    """The adapters under the `thinkjepa.datasets` entry-point group, loaded once; a plug-in that fails
    to load, or breaks the contract, is one line naming it."""
    global _plugins
    if _plugins is not None:
        return _plugins
    from importlib.metadata import entry_points

    found: dict[str, PluginAdapter] = {}
    for ep in entry_points(group=GROUP):
        where = f"dataset plug-in {ep.name} ({ep.value})"
        try:
            cls = ep.load()
        except Exception as e:
            raise UserError(f"{where} failed to import: {type(e).__name__}: {e}") from None
        if not (isinstance(cls, type) and issubclass(cls, DatasetAdapter)):
            raise UserError(f"{where}: names {cls!r}, not a DatasetAdapter subclass")
        if ep.name in ADAPTERS:
            raise UserError(f"{where}: the name {ep.name!r} is a built-in adapter's; register it under another name")
        pipeline = Path(getattr(cls, "pipeline_file", "") or "")
        if not pipeline.is_file():
            raise UserError(f"{where}: its pipeline_file {str(pipeline) or '(unset)'!r} is not a file; set the class "
                            "attribute pipeline_file to the adapter's pipeline TOML")
        dist = f"{ep.dist.name} {ep.dist.version}" if ep.dist is not None else "no distribution"
        found[ep.name] = PluginAdapter(cls, f"{ep.value} ({dist})", pipeline)
    _plugins = found
    return found


def adapter_names() -> list[str]:
    return sorted(ADAPTERS) + sorted(plugins())


def get_adapter(name: str) -> DatasetAdapter:
    if name in ADAPTERS:
        return ADAPTERS[name]()
    plug = plugins().get(name)
    if plug is None:
        raise UserError(f"unknown dataset adapter '{name}' (known: {', '.join(adapter_names())})")
    return plug.cls()


def available_datasets() -> list[str]:
    """The shipped pipelines (stage two's experiment grids live in their own folder, pipelines/grids/),
    then the dataset plug-ins' (docs/datasets.md)."""
    shipped = sorted(p.name[:-5] for p in pipeline_dir().iterdir() if p.name.endswith(".toml"))
    return shipped + sorted(n for n in plugins() if n not in shipped)


def resolve_pipeline(dataset: str) -> Pipeline:
    """`--dataset NAME` -> the shipped pipelines/NAME.toml, or a dataset plug-in's pipeline; a path to a
    .toml file also works."""
    if dataset.endswith(".toml"):
        return load_pipeline_file(Path(dataset))
    entry = pipeline_dir() / f"{dataset}.toml"
    if not entry.is_file():
        plug = plugins().get(dataset)
        if plug is not None:
            return load_pipeline_file(plug.pipeline)
        raise UserError(f"unknown dataset '{dataset}' (known: {', '.join(available_datasets())}; or pass a pipeline .toml)")
    with resources.as_file(entry) as path:
        return load_pipeline_file(path)
