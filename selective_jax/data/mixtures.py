"""The paper's training mixtures, with the official multipliers, as configuration.

Multipliers, crop sizes and step counts are those of the official ``fetch_dataloader``
(``core/stereo_datasets.py``) and the README training commands; ``dataset * k`` there
repeats a dataset's list k times, which :class:`MixtureSource` does by index arithmetic.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from selective_jax.data.readers import build_dataset
from selective_jax.errors import DatasetError


@dataclasses.dataclass(frozen=True)
class Component:
    dataset: str  # a readers.build_dataset name
    root_key: str  # the key of its folder in build_mixture's ``roots``
    multiplier: int = 1
    options: tuple[tuple[str, Any], ...] = ()  # reader keyword arguments


@dataclasses.dataclass(frozen=True)
class MixtureRecipe:
    """A training stage. ``crop_size=None`` means the model's default ``--image_size``
    (320x720 for Selective-RAFT, 320x736 for Selective-IGEV); ``max_disp=None`` the default 192."""

    components: tuple[Component, ...]
    num_steps: int
    crop_size: tuple[int, int] | None = None
    batch_size: int = 8
    max_disp: int | None = None


_FINALPASS = (("dstype", "frames_finalpass"),)
_SCENEFLOW = Component("sceneflow", "sceneflow", 1, _FINALPASS)
_MIDDLEBURY_200 = tuple(Component(f"middlebury_{year}", "middlebury", 200) for year in ("2005", "2006", "2014", "2021"))

RECIPES: dict[str, MixtureRecipe] = {
    "sceneflow": MixtureRecipe((_SCENEFLOW,), num_steps=200_000),
    "kitti": MixtureRecipe((Component("kitti2012", "kitti2012"), Component("kitti2015", "kitti2015")), num_steps=50_000),
    # fetch_dataloader 'eth3d_train': tartanair + sceneflow + sintel*50 + eth3d*1000 + instereo2k*100 + crestereo*2
    "eth3d_stage1": MixtureRecipe((
        Component("tartanair", "tartanair"),
        _SCENEFLOW,
        Component("sintel", "sintel", 50),
        Component("eth3d", "eth3d", 1000),
        Component("instereo2k", "instereo2k", 100),
        Component("crestereo", "crestereo", 2),
    ), num_steps=300_000, crop_size=(384, 512)),
    # 'eth3d_finetune': eth3d*1000 + instereo2k*10 + crestereo
    "eth3d_stage2": MixtureRecipe((
        Component("eth3d", "eth3d", 1000),
        Component("instereo2k", "instereo2k", 10),
        Component("crestereo", "crestereo"),
    ), num_steps=90_000),
    # 'middlebury_train': tartanair + sceneflow + fallingthings + instereo2k*50 + carla*50 + crestereo
    #                     + mb2005*200 + mb2006*200 + mb2014*200 + mb2021*200 + MiddEval3-H*200
    "middlebury_stage1": MixtureRecipe((
        Component("tartanair", "tartanair"),
        _SCENEFLOW,
        Component("fallingthings", "fallingthings"),
        Component("instereo2k", "instereo2k", 50),
        Component("carla", "carla", 50),
        Component("crestereo", "crestereo"),
        *_MIDDLEBURY_200,
        Component("middeval3_H", "middlebury", 200),
    ), num_steps=200_000, crop_size=(384, 512)),
    # 'middlebury_finetune': crestereo + instereo2k*50 + carla*50 + mb2005..2021*200
    #                        + MiddEval3-H*200 + MiddEval3-F*200 + fallingthings*5
    "middlebury_stage2": MixtureRecipe((
        Component("crestereo", "crestereo"),
        Component("instereo2k", "instereo2k", 50),
        Component("carla", "carla", 50),
        *_MIDDLEBURY_200,
        Component("middeval3_H", "middlebury", 200),
        Component("middeval3_F", "middlebury", 200),
        Component("fallingthings", "fallingthings", 5),
    ), num_steps=100_000, crop_size=(384, 768), max_disp=768),
}

# The official --train_datasets names.
ALIASES = {
    "eth3d_train": "eth3d_stage1",
    "eth3d_finetune": "eth3d_stage2",
    "middlebury_train": "middlebury_stage1",
    "middlebury_finetune": "middlebury_stage2",
}


class MixtureSource:
    """Concatenation of random-access sources, each repeated ``multiplier`` times."""

    def __init__(self, parts: Sequence[tuple[Any, int]]):
        if not parts:
            raise DatasetError("a mixture needs at least one source")
        for source, multiplier in parts:
            if multiplier < 1 or len(source) == 0:
                raise DatasetError(f"mixture part {source!r} x {multiplier} is empty")
        self.parts = [(source, int(multiplier)) for source, multiplier in parts]
        self._ends = np.cumsum([len(source) * multiplier for source, multiplier in self.parts])

    def __len__(self) -> int:
        return int(self._ends[-1])

    def __repr__(self) -> str:
        return "MixtureSource(" + " + ".join(f"{s!r} x {m}" for s, m in self.parts) + f"; {len(self)} samples)"

    def locate(self, index: int) -> tuple[int, int]:
        """(part number, index within that part's source) of mixture index ``index``."""
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"mixture index {index} out of range for {len(self)} samples")
        part = int(np.searchsorted(self._ends, index, side="right"))
        start = int(self._ends[part - 1]) if part else 0
        return part, (index - start) % len(self.parts[part][0])

    def __getitem__(self, index: int) -> dict:
        part, inner = self.locate(index)
        return self.parts[part][0][inner]


def get_recipe(name: str) -> MixtureRecipe:
    """The recipe called ``name`` (a key of ``RECIPES`` or an official ``--train_datasets`` alias)."""
    key = ALIASES.get(name, name)
    if key not in RECIPES:
        raise DatasetError(f"unknown mixture {name!r}; known: {', '.join(list(RECIPES) + list(ALIASES))}")
    return RECIPES[key]


def build_mixture(recipe: str, roots: Mapping[str, str]) -> MixtureSource:
    """Builds the mixture ``recipe`` from dataset folders ``roots`` (keys as the recipe's
    ``root_key``s: sceneflow, kitti2012, kitti2015, eth3d, middlebury, tartanair, sintel,
    crestereo, instereo2k, fallingthings, carla)."""
    stage = get_recipe(recipe)
    missing = sorted({c.root_key for c in stage.components} - set(roots))
    if missing:
        raise DatasetError(f"mixture {recipe!r} needs roots for: {', '.join(missing)}")
    return MixtureSource([(build_dataset(c.dataset, roots[c.root_key], "training", **dict(c.options)), c.multiplier)
                          for c in stage.components])
