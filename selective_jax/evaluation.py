"""The paper's evaluation protocols, computed as the official ``evaluate_stereo.py`` does.

Command line (``eval.py`` at the top of the repository)::

    python eval.py --model selective_igev --checkpoint sceneflow.msgpack \\
        --dataset sceneflow --root /data/SceneFlow --iters 32
    python eval.py --checkpoint sceneflow.msgpack --dataset sceneflow --root /data/SceneFlow \\
        --regions edges                                   # paper Table "tab:edge"
    python eval.py --checkpoint sceneflow.msgpack --dataset sceneflow --root /data/SceneFlow \\
        --iters 1 2 3 4 8 32                              # paper Table "tab:number"

One protocol per dataset (:func:`sceneflow_protocol`, :func:`kitti_protocol`,
:func:`eth3d_protocol`, :func:`middlebury_protocol`); each docstring states its mask,
thresholds and aggregation. Common to all, as in the official code:

* Images are padded by edge replication to multiples of 32, split evenly with the odd
  pixel at the bottom and right (``InputPadder(divis_by=32)``), and the prediction is
  cropped back (:mod:`selective_jax.inference`).
* The error is ``|pred - gt|`` in pixels. Our models and readers use positive disparity;
  the official Selective-RAFT code compares negative predictions with negated ground
  truth (its dataset stores ``flow = -disp``), which gives the same absolute errors and
  the same ``|gt| < 192`` masks.
* A pixel counts where the reader's ``valid >= 0.5`` and the protocol's extra mask hold.
* "bad-x" / ">x px" is the share of counted pixels with error strictly above x, in percent.
* A NaN or infinite prediction at a counted pixel is an error of inf px
  (:func:`selective_jax.metrics.absolute_error`): an outlier at every threshold, and an
  EPE of inf; the table says how many such pixels there were.

Aggregations (the paper's numbers depend on them):

* ``per_image``: the metric of every pair over its own pixels, then the mean over pairs
  (``np.mean``: a pair without counted pixels makes the result NaN, as officially).
* ``per_batch``: pairs are taken 8 at a time in reader order (the official DataLoader,
  ``batch_size=8``, ``drop_last=False``, so the last batch may be short); the metric over
  all pixels of a batch, then ``np.nanmean`` over batches.
* ``pooled``: the metric over the pixels of all pairs together.

Every prediction is made with batch size 1: in test mode the networks treat each sample
independently (frozen batch norm, per-sample instance norm), so the Scene Flow batches of
8 are an aggregation, not a forward-pass, matter.

The iteration sweep is one forward (:class:`selective_jax.inference.Forward`).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import inspect
import json
import math
import statistics
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import jax
import numpy as np
from tqdm import tqdm

from selective_jax import files, metrics
from selective_jax.data.readers import build_dataset
from selective_jax.errors import UserError
from selective_jax.inference import Forward, load_model, pad_to_multiple, prefer_memory_scheduler, unpad
from selective_jax.models.registry import MODELS

DATASETS = ("sceneflow", "kitti2012", "kitti2015", "eth3d", "middlebury")
MAX_EVAL_DISP = 192.0  # the official Scene Flow and KITTI evaluations drop |gt| >= 192
SCENEFLOW_BATCH = 8  # the official Scene Flow DataLoader's batch size
KITTI_RELATIVE = 0.05  # the KITTI benchmark's outlier: > 3 px and > 5 % of the true disparity
# cv2.Canny takes its two thresholds as required arguments; 100 and 200 are the values of
# OpenCV's Canny tutorial. The authors say they used cv2.Canny with its default parameters
# (apertureSize=3, L2gradient=False), which these keep.
CANNY_THRESHOLDS = (100.0, 200.0)

PER_IMAGE, PER_BATCH, POOLED = "per_image", "per_batch", "pooled"
ALL = "all"  # the region of every counted pixel


class EvalError(UserError):
    """Input the evaluation cannot run on; the message is one line saying what to do."""


# ---------------------------------------------------------------------------- protocols


@dataclasses.dataclass(frozen=True)
class Metric:
    """One number of a table.

    ``threshold`` None makes it the EPE (mean error, px); otherwise it is the share (%)
    of pixels whose error exceeds ``threshold`` px and, where ``relative`` is set, also
    exceeds ``relative * |gt|`` (the KITTI benchmark's D1). ``region`` names the mask
    it is computed over, ``aggregation`` how pairs are combined.
    """

    key: str
    label: str
    region: str
    aggregation: str
    threshold: float | None = None
    relative: float | None = None

    def is_outlier(self, error: np.ndarray, gt: np.ndarray) -> np.ndarray:
        outlier = error > self.threshold
        if self.relative is not None:
            outlier &= error > self.relative * np.abs(gt)
        return outlier


@dataclasses.dataclass(frozen=True)
class Protocol:
    """A dataset's evaluation: which reader, which pixels (``regions``: sample -> named
    boolean masks, ``all`` among them), which metrics, the batch length of ``per_batch``
    metrics, the regions that split ``all`` (their shares are reported) and the
    protocol's description (its function's docstring)."""

    dataset: str
    reader: str
    title: str
    regions: Callable[[Mapping[str, Any]], dict[str, np.ndarray]]
    metrics: tuple[Metric, ...]
    batch_size: int = 1
    partition: tuple[str, ...] = ()
    description: str = ""


def _valid(sample: Mapping[str, Any]) -> np.ndarray:
    return np.asarray(sample["valid"]) >= 0.5


def _below_max_disp(sample: Mapping[str, Any]) -> np.ndarray:
    return _valid(sample) & (np.abs(np.asarray(sample["disp"])) < MAX_EVAL_DISP)


def _non_occluded(sample: Mapping[str, Any]) -> np.ndarray:
    return _valid(sample) & (np.asarray(sample["nocc"]) >= 0.5)


def canny_edges(left: np.ndarray, thresholds: tuple[float, float] = CANNY_THRESHOLDS) -> np.ndarray:
    """Edge pixels of the paper's edge / non-edge split: ``cv2.Canny`` on the left image
    (uint8 RGB) converted to grey (``COLOR_RGB2GRAY``), hysteresis thresholds
    ``thresholds`` (low, high), ``apertureSize=3``, ``L2gradient=False``, no dilation.
    Returns a boolean (H, W) map, True on edges."""
    grey = cv2.cvtColor(np.ascontiguousarray(left, np.uint8), cv2.COLOR_RGB2GRAY)
    low, high = thresholds
    return cv2.Canny(grey, low, high, apertureSize=3, L2gradient=False) > 0


def sceneflow_protocol(edge_regions: bool = False, canny_thresholds: tuple[float, float] = CANNY_THRESHOLDS) -> Protocol:
    """Scene Flow: FlyingThings3D TEST, finalpass (reader ``things_test``), as the official
    ``validate_sceneflow``.

    Mask: ``valid >= 0.5`` (the PFM disparity is finite and below 1024 px) and
    ``|gt| < 192``. Metrics: EPE (px); ">1px" (error > 1 px, %), the number the paper's
    Scene Flow ablation tables report, which the released code does not compute; and
    ">3px" (error > 3 px, %), which the released code prints as "D1".

    Aggregation: ``per_batch`` for every metric: pairs in reader order in batches of 8
    (the official DataLoader: batch_size=8, drop_last=False), each batch's mean over all
    its masked pixels, then ``np.nanmean`` over batches.

    ``edge_regions`` adds the edge / non-edge split (paper table ``tab:edge``): edges are
    :func:`canny_edges` of the left image (grey, thresholds ``canny_thresholds``, no
    dilation), intersected with the mask above; non-edges are the rest of the mask. EPE
    and >1px in each, aggregated per batch as above (a batch without edge pixels is NaN
    and skipped by the nanmean). The released code has no edge split; the authors name
    cv2.Canny with default parameters (Selective-Stereo issues 16 and 41).
    """
    metrics = [
        Metric("epe", "EPE (px)", ALL, PER_BATCH),
        Metric("bad1", ">1px (%)", ALL, PER_BATCH, threshold=1.0),
        Metric("d1", ">3px (%)", ALL, PER_BATCH, threshold=3.0),
    ]
    if edge_regions:
        for region, name in (("edges", "Edges"), ("non_edges", "Non-Edges")):
            metrics += [
                Metric(f"{region}/epe", f"{name} EPE (px)", region, PER_BATCH),
                Metric(f"{region}/bad1", f"{name} >1px (%)", region, PER_BATCH, threshold=1.0),
            ]

    def regions(sample):
        mask = _below_max_disp(sample)
        if not edge_regions:
            return {ALL: mask}
        edges = canny_edges(sample["left"], canny_thresholds)
        return {ALL: mask, "edges": mask & edges, "non_edges": mask & ~edges}

    return Protocol("sceneflow", "things_test", "Scene Flow (FlyingThings3D TEST, finalpass)", regions,
                    tuple(metrics), SCENEFLOW_BATCH, ("edges", "non_edges") if edge_regions else (),
                    inspect.cleandoc(sceneflow_protocol.__doc__))


def kitti_protocol(year: int) -> Protocol:
    """KITTI 2012 or 2015, training split (reader ``kitti2012`` / ``kitti2015``: 2012
    ``colored_0/1`` + ``disp_occ``, 2015 ``image_2/3`` + ``disp_occ_0``), as the official
    ``validate_kitti``.

    Mask: ``valid >= 0.5`` (the 16-bit PNG is non-zero) and ``|gt| < 192``.

    * EPE (px): ``per_image``, each pair's mean error, then the mean over pairs.
    * D1 ">3px" (error > 3 px, %): ``pooled`` over the masked pixels of all pairs (the
      official code concatenates every pair's outlier map before averaging).
    * D1-all (the KITTI benchmark's outlier: error > 3 px and > 5 % of |gt|, %), which
      the official code does not compute: ``pooled`` like the benchmark's devkit, over
      every valid pixel (``valid >= 0.5``, no 192 px cut: the benchmark has none).
    """
    if year not in (2012, 2015):
        raise EvalError(f"KITTI year must be 2012 or 2015, got {year}")
    metrics = (
        Metric("epe", "EPE (px)", ALL, PER_IMAGE),
        Metric("d1", "D1 >3px (%)", ALL, POOLED, threshold=3.0),
        Metric("d1_kitti", "D1-all >3px&>5% (%)", "benchmark", POOLED, threshold=3.0, relative=KITTI_RELATIVE),
    )

    def regions(sample):
        return {ALL: _below_max_disp(sample), "benchmark": _valid(sample)}

    return Protocol(f"kitti{year}", f"kitti{year}", f"KITTI {year} (training)", regions, metrics,
                    description=inspect.cleandoc(kitti_protocol.__doc__))


def eth3d_protocol() -> Protocol:
    """ETH3D two-view, training split (reader ``eth3d``), as the official ``validate_eth3d``.

    Mask: ``valid >= 0.5`` (``disp0GT.pfm`` finite and below 1024 px; inf is unknown) and
    non-occluded (``mask0nocc.png == 255``). No 192 px cut.
    Metrics: bad-1.0 (error > 1 px, %) and EPE (px), both ``per_image``: each pair's value
    over its own pixels, then the mean over pairs.
    """
    metrics = (
        Metric("bad1", "Bad 1.0 (%)", ALL, PER_IMAGE, threshold=1.0),
        Metric("epe", "EPE (px)", ALL, PER_IMAGE),
    )
    return Protocol("eth3d", "eth3d", "ETH3D two-view (training)", lambda s: {ALL: _non_occluded(s)}, metrics,
                    description=inspect.cleandoc(eth3d_protocol.__doc__))


def middlebury_protocol(resolution: str = "F") -> Protocol:
    """Middlebury: MiddEval3 training at resolution F (full, the official default), H or Q
    (reader ``middeval3_<resolution>``), as the official ``validate_middlebury``.

    Mask: ``valid >= 0.5``, which the official reader (``readDispMiddlebury``) already sets
    to the non-occluded mask ``mask0nocc.png == 255`` (our reader also drops non-finite
    ground truth), and again non-occluded (``mask0nocc.png == 255``). No 192 px cut.
    Metrics: bad-2.0 (error > 2 px, %) and EPE (px), both ``per_image``: each pair's
    value over its own pixels, then the mean over pairs.
    """
    if resolution not in ("F", "H", "Q"):
        raise EvalError(f"--resolution must be F, H or Q, got {resolution!r}")
    metrics = (
        Metric("bad2", "Bad 2.0 (%)", ALL, PER_IMAGE, threshold=2.0),
        Metric("epe", "EPE (px)", ALL, PER_IMAGE),
    )
    return Protocol("middlebury", f"middeval3_{resolution}", f"Middlebury (MiddEval3 training{resolution})",
                    lambda s: {ALL: _non_occluded(s)}, metrics,
                    description=inspect.cleandoc(middlebury_protocol.__doc__))


def get_protocol(dataset: str, *, resolution: str = "F", edge_regions: bool = False,
                 canny_thresholds: tuple[float, float] = CANNY_THRESHOLDS) -> Protocol:
    """The protocol of a ``--dataset`` name (one of ``DATASETS``)."""
    if edge_regions and dataset != "sceneflow":
        raise EvalError(f"--regions edges is the paper's split of Scene Flow; it is not defined for {dataset}")
    if dataset == "sceneflow":
        return sceneflow_protocol(edge_regions, canny_thresholds)
    if dataset in ("kitti2012", "kitti2015"):
        return kitti_protocol(int(dataset[-4:]))
    if dataset == "eth3d":
        return eth3d_protocol()
    if dataset == "middlebury":
        return middlebury_protocol(resolution)
    raise EvalError(f"unknown dataset {dataset!r}; choose one of {', '.join(DATASETS)}")


# -------------------------------------------------------------------------- statistics


@dataclasses.dataclass(frozen=True)
class PairStats:
    """The sums of one pair from which every aggregation follows: per region the counted
    pixels and the sum of their errors, per outlier metric the pixels over its threshold;
    and the counted pixels (of any region) whose prediction is NaN or inf."""

    name: str
    pixels: Mapping[str, int]
    error_sums: Mapping[str, float]
    outliers: Mapping[str, int]
    non_finite: int = 0

    def numerator(self, metric: Metric) -> float:
        return self.error_sums[metric.region] if metric.threshold is None else self.outliers[metric.key]

    def value(self, metric: Metric) -> float:
        """The metric over this pair alone (px or %); NaN without counted pixels."""
        return _ratio(self.numerator(metric), self.pixels[metric.region], metric)


def _ratio(numerator: float, pixels: int, metric: Metric) -> float:
    if pixels == 0:
        return float("nan")
    return (1.0 if metric.threshold is None else 100.0) * numerator / pixels


def pair_stats(protocol: Protocol, name: str, pred: np.ndarray, gt: np.ndarray,
               regions: Mapping[str, np.ndarray]) -> PairStats:
    """Sums of one pair: ``pred`` and ``gt`` (H, W) disparities, ``regions`` the
    protocol's masks of this pair (``protocol.regions(sample)``)."""
    try:
        error = metrics.absolute_error(pred, gt)
    except ValueError as problem:
        raise EvalError(f"{name}: {problem}") from None
    gt = np.asarray(gt, np.float64)
    pixels = {region: int(mask.sum()) for region, mask in regions.items()}
    error_sums = {region: float(error[mask].sum()) for region, mask in regions.items()}
    outliers = {
        m.key: int(m.is_outlier(error[regions[m.region]], gt[regions[m.region]]).sum())
        for m in protocol.metrics if m.threshold is not None
    }
    counted = np.logical_or.reduce([np.asarray(mask) for mask in regions.values()])
    return PairStats(name, pixels, error_sums, outliers, metrics.non_finite(pred, counted))


def aggregate(protocol: Protocol, stats: Sequence[PairStats]) -> dict[str, float]:
    """Every metric of the protocol over the pairs, by its aggregation (module docstring)."""
    results = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # means of empty or all-NaN lists are NaN
        for metric in protocol.metrics:
            if metric.aggregation == PER_IMAGE:
                value = np.mean([s.value(metric) for s in stats])
            elif metric.aggregation == PER_BATCH:
                batches = [stats[i:i + protocol.batch_size] for i in range(0, len(stats), protocol.batch_size)]
                value = np.nanmean([
                    _ratio(sum(s.numerator(metric) for s in batch), sum(s.pixels[metric.region] for s in batch), metric)
                    for batch in batches
                ])
            elif metric.aggregation == POOLED:
                value = _ratio(sum(s.numerator(metric) for s in stats), sum(s.pixels[metric.region] for s in stats), metric)
            else:
                raise ValueError(f"unknown aggregation {metric.aggregation!r}")
            results[metric.key] = float(value)
    return results


# ------------------------------------------------------------------------------ running


@dataclasses.dataclass
class Evaluation:
    """Per iteration count: the pairs' sums and the aggregated metrics; and the timing."""

    protocol: Protocol
    iters: tuple[int, ...]
    stats: dict[int, list[PairStats]]
    results: dict[int, dict[str, float]]
    seconds: list[float]
    compile_seconds: dict[str, float]
    forward_mode: str
    device: str

    @property
    def pairs(self) -> int:
        return len(next(iter(self.stats.values())))

    def non_finite(self) -> dict[int, int]:
        """Per iteration count, the counted pixels of all pairs predicted NaN or inf."""
        return {k: sum(s.non_finite for s in pairs) for k, pairs in self.stats.items()}

    def region_fractions(self) -> dict[str, float]:
        """Share of the counted pixels of all pairs in each region of the protocol's
        partition (e.g. edges, non-edges)."""
        stats = next(iter(self.stats.values()))
        total = sum(s.pixels[ALL] for s in stats)
        return {region: sum(s.pixels[region] for s in stats) / total if total else float("nan")
                for region in self.protocol.partition}

    def timing(self) -> dict[str, Any]:
        return {
            "device": self.device,
            "forward": self.forward_mode,
            "seconds_per_pair_mean": statistics.fmean(self.seconds) if self.seconds else None,
            "seconds_per_pair_median": statistics.median(self.seconds) if self.seconds else None,
            "timed_pairs": len(self.seconds),
            "compile_seconds": self.compile_seconds,
        }

    def to_json(self) -> dict[str, Any]:
        return {
            "dataset": self.protocol.dataset,
            "reader": self.protocol.reader,
            "title": self.protocol.title,
            "protocol": self.protocol.description,
            "metrics": [dataclasses.asdict(m) for m in self.protocol.metrics],
            "units": {m.key: "px" if m.threshold is None else "%" for m in self.protocol.metrics},
            "pairs": self.pairs,
            "iters": list(self.iters),
            "results": {str(k): v for k, v in self.results.items()},
            "non_finite_pixels": {str(k): v for k, v in self.non_finite().items()},
            "region_fractions": self.region_fractions(),
            "timing": self.timing(),
            "per_pair": [
                {"name": s.name, "iters": k, "pixels": dict(s.pixels), "non_finite": s.non_finite,
                 **{m.key: s.value(m) for m in self.protocol.metrics}}
                for k, pairs in self.stats.items() for s in pairs
            ],
        }


def device_description() -> str:
    device = jax.devices()[0]
    return f"{device.platform}: {device.device_kind}"


def evaluate(protocol: Protocol, source: Sequence[Mapping[str, Any]], forward: Forward, variables,
             limit: int | None = None, progress: bool = True) -> Evaluation:
    """Run ``forward`` with ``variables`` on every pair of ``source`` (or the first
    ``limit``) and score it.

    Each pair is padded, predicted once for all iteration counts and cropped; the time of
    its forward is measured after compilation (compiling a new shape is timed apart)."""
    count = len(source) if limit is None else min(limit, len(source))
    if not count:
        raise EvalError(f"{protocol.title}: no pairs to evaluate")
    stats: dict[int, list[PairStats]] = {k: [] for k in forward.iters}
    seconds = []
    bar = tqdm(range(count), unit="pair", disable=None if progress else True, file=sys.stderr)
    try:
        for index in bar:
            sample = source[index]
            left, padding = pad_to_multiple(sample["left"][None], forward.multiple)
            right, _ = pad_to_multiple(sample["right"][None], forward.multiple)
            if not forward.is_compiled(left.shape, left.dtype):
                bar.set_postfix_str(f"compiling for {left.shape[1]}x{left.shape[2]}")
                forward.compile(variables, left.shape, left.dtype)
                bar.set_postfix_str("")
            result = forward(variables, left, right)
            seconds.append(result.seconds)
            regions = protocol.regions(sample)
            for k, disparity in zip(forward.iters, result.disparity):
                stats[k].append(pair_stats(protocol, sample["name"], unpad(disparity, padding)[0], sample["disp"], regions))
    finally:
        bar.close()
    results = {k: aggregate(protocol, pairs) for k, pairs in stats.items()}
    return Evaluation(protocol, forward.iters, stats, results, seconds, dict(forward.compile_seconds),
                      forward.mode, device_description())


# ------------------------------------------------------------------------------- tables


def _format(value: float, metric: Metric) -> str:
    if math.isnan(value):
        return "nan"
    return f"{value:.3f}" if metric.threshold is None else f"{value:.2f}"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"

    return [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(r) for r in rows)]


def format_table(evaluation: Evaluation, model: str) -> str:
    """The results as the paper's tables read: one row per model with a column per metric
    (region columns as table ``tab:edge``), or, for an iteration sweep, a column per
    iteration count and a row per metric (as table ``tab:number``)."""
    protocol = evaluation.protocol
    iters = evaluation.iters
    title = (f"{protocol.title}: {model}, {evaluation.pairs} pair{'s' * (evaluation.pairs != 1)}, "
             f"{'/'.join(map(str, iters))} iteration{'s' * (iters != (1,))}")
    if len(iters) == 1:
        results = evaluation.results[iters[0]]
        lines = _markdown(["Model", *(m.label for m in protocol.metrics)],
                          [[model, *(_format(results[m.key], m) for m in protocol.metrics)]])
    else:
        lines = _markdown([f"{model}: iterations", *map(str, iters)],
                          [[m.label, *(_format(evaluation.results[k][m.key], m) for k in iters)] for m in protocol.metrics])
    timing = evaluation.timing()
    footer = [f"{region}: {100 * fraction:.2f}% of the counted pixels"
              for region, fraction in evaluation.region_fractions().items()]
    footer += [f"{count} counted pixel{'s' * (count != 1)} predicted NaN or inf"
               f"{f' at {k} iterations' if len(iters) > 1 else ''}: each counts as an error of inf px"
               for k, count in evaluation.non_finite().items() if count]
    if evaluation.seconds:
        footer.append(f"time per pair {timing['seconds_per_pair_mean']:.3f} s (median "
                      f"{timing['seconds_per_pair_median']:.3f} s, {timing['timed_pairs']} pairs, after compilation; "
                      f"{evaluation.forward_mode}) on {evaluation.device}")
    return "\n".join([title, *lines, *footer])


# -------------------------------------------------------------------------------- model


def load_run_config(spec: str):
    """The ml_collections config of ``FILE.py[:ARG]`` (``get_config(ARG)``), as train.py reads it."""
    path, _, argument = spec.partition(":")
    if not Path(path).is_file():
        raise EvalError(f"--config {path}: no such file; give the config file the run was trained with")
    module_spec = importlib.util.spec_from_file_location(f"_eval_config_{Path(path).stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise EvalError(f"--config {path} defines no get_config()")
    return module.get_config(argument) if argument else module.get_config()


# ------------------------------------------------------------------------- command line


class _Parser(argparse.ArgumentParser):
    """Usage errors as one ``error: ...`` line (exit status 2), like every other bad input."""

    def error(self, message):
        raise EvalError(message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python eval.py",
        description="Evaluate any registered model with the paper's per-dataset protocols "
                    "(the official evaluate_stereo.py).",
    )
    parser.add_argument("--model", choices=sorted(MODELS), help="the registered model; read from a converted checkpoint, "
                                                             "told from an official .pth's keys")
    parser.add_argument("--checkpoint", required=True, metavar="PATH",
                        help="a converted .msgpack, an official .pth (needs torch) or a training workdir (with --config)")
    parser.add_argument("--config", metavar="FILE.py[:MODEL]",
                        help="for a workdir: the config file it was trained with, e.g. configs/sceneflow.py:selective_raft")
    parser.add_argument("--dataset", required=True, choices=DATASETS,
                        help="sceneflow (FlyingThings3D TEST finalpass), kitti2012, kitti2015 (training), "
                             "eth3d (two-view training), middlebury (MiddEval3 training)")
    parser.add_argument("--root", required=True, metavar="DIR",
                        help="the dataset's folder, as docs/datasets.md lays it out (KITTI: the year's folder; "
                             "Middlebury: the folder holding MiddEval3/)")
    parser.add_argument("--resolution", choices=("F", "H", "Q"), default="F",
                        help="Middlebury: MiddEval3 trainingF (the official default), H or Q")
    parser.add_argument("--iters", type=int, nargs="+", default=[32], metavar="N",
                        help="refinement iterations (default 32, the official evaluation's); several "
                             "(e.g. 1 2 3 4 8 32, paper table tab:number) run as one sweep")
    parser.add_argument("--regions", choices=("all", "edges"), default="all",
                        help="sceneflow: 'edges' adds the edge / non-edge split of paper table tab:edge "
                             "(Canny on the grey left image)")
    parser.add_argument("--canny-thresholds", type=float, nargs=2, default=list(CANNY_THRESHOLDS),
                        metavar=("LOW", "HIGH"), help="cv2.Canny hysteresis thresholds for --regions edges "
                                                      "(default 100 200)")
    parser.add_argument("--precision", choices=("float32", "bfloat16"), default="float32",
                        help="compute dtype (the official evaluation runs float32)")
    parser.add_argument("--limit", type=int, metavar="N", help="evaluate only the first N pairs (a quick check)")
    parser.add_argument("--output", metavar="FILE.json",
                        help="where the results go (default outputs/eval/<model>_<dataset>.json)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    prefer_memory_scheduler()  # full-resolution Middlebury fits in half the memory
    try:
        args = build_parser().parse_args(argv)
        if args.limit is not None and args.limit < 1:
            raise EvalError(f"--limit must be at least 1, got {args.limit}")
        low, high = args.canny_thresholds
        if not 0 <= low <= high:
            raise EvalError(f"--canny-thresholds LOW HIGH needs 0 <= LOW <= HIGH, got {low:g} {high:g}")
        protocol = get_protocol(args.dataset, resolution=args.resolution, edge_regions=args.regions == "edges",
                                canny_thresholds=(low, high))
        source = build_dataset(protocol.reader, args.root, "training" if protocol.reader != "things_test" else "test")
        run_config = load_run_config(args.config) if args.config else None
        loaded = load_model(args.checkpoint, args.model, run_config=run_config, overrides={"dtype": args.precision})
        spec, config = loaded.spec, loaded.config
        output = Path(args.output or f"outputs/eval/{spec.name}_{args.dataset}.json")
        problem = files.output_problem(output, "--output", create_folder=True)
        if problem:  # before the evaluation, not after it
            raise EvalError(problem)
        forward = Forward(spec, config, args.iters)
        evaluation = evaluate(protocol, source, forward, jax.device_put(loaded.variables), args.limit,
                              progress=not args.no_progress)
        print(format_table(evaluation, spec.name))  # first: a failed write keeps the table
        payload = {"model": spec.name, "checkpoint": str(args.checkpoint), "config": dataclasses.asdict(config),
                   "root": str(args.root), **evaluation.to_json()}
        replaced = output.is_file()
        try:
            files.write_text(output, json.dumps(payload, indent=2, allow_nan=True))
        except OSError as error:
            raise EvalError(f"--output {files.write_problem(output, error)}") from None
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {output}{' (replaced the file that was there)' * replaced}")
    return 0
