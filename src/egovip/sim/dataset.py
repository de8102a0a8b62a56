"""Training sets from many motions: ``egovip dataset --motions DIR_OR_NAMES --out DIR``.

Every (clip, body, mirror) triple is one job that synthesises a sequence on a random adult
body (``egovip.sim.synth.simulate``) and writes:

* an inertial/ground-truth sequence for the orientation network (paper 4.5) and the baselines,
  with all 8 IMU sites, and
* detector samples (paper 4.2): every ``image_stride``-th frame's two views with their labels.

Layout (docs/capture.md has the full field list)::

    DIR/dataset.json                      the config, the clip list, each clip's split
    DIR/sequences/<split>/<job>.npz       IMU signals + ground truth of one job
    DIR/detector/<split>/<job>/<frame>_<view>.<ext>   images
    DIR/detector/<split>/<job>/labels.npz per image: frame, view, px, depth, inv_depth, code
    DIR/done/<job>.json                   written last: a job is done iff its marker exists

A killed build resumes where it stopped: finished jobs are skipped, a job in progress writes
into a temporary folder that is replaced, never half-kept. Splits are by clip: a clip's split is
a function of its name and the seed only (``split_of``), so adding clips never moves another
clip between splits, and the mirrored copy of a clip stays in its clip's split.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egovip.errors import InputError, load_json

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")


@dataclass
class DatasetConfig:
    """How a training set is built."""

    seconds: float | None = None
    """Cap on seconds per clip (None: the whole clip; built-in motions default to 8 s)."""
    seed: int = 0
    """Seed of the splits, the bodies and every random choice."""
    workers: int = 2
    """Parallel worker processes."""
    imus: int = 8
    """IMU sites simulated per sequence (8 keeps the data usable for ours and ours8)."""
    bodies_per_clip: int = 1
    """Random bodies each clip is synthesised on."""
    first_body: int = 0
    """Index of the first body (``b{first_body}`` .. ``b{first_body + bodies_per_clip - 1}``). A
    body is a function of the seed and its job name only, so ``first_body=1`` builds exactly the
    second body of a ``bodies_per_clip=2`` set: more bodies for a training set without rendering
    the ones it has (``egovip train detector --data A B`` trains on both)."""
    splits: tuple[str, ...] = SPLITS
    """Build only the clips of these splits (a clip's split does not depend on this)."""
    mirror: bool = True
    """Also synthesise each clip mirrored left to right (paper 3.2)."""
    image_stride: int = 3
    """Keep every N-th frame's images for the detector set (0: no images)."""
    image_format: str = "jpg"
    """Detector images as jpg (small) or png (lossless)."""
    test_fraction: float = 0.15
    val_fraction: float = 0.05
    max_clips: int | None = None
    """Use at most this many clips (sorted by name), for quick builds."""
    shape_ranges: dict | None = None
    """``{phenotype: [lo, hi]}`` for the random bodies instead of the adult ranges
    (``Shape.random``), e.g. heavy bodies for a detector set; None: the adult ranges. A folder
    keeps the ranges it was built with (another --shape-range needs another --out)."""


def split_of(clip: str, seed: int = 0, test_fraction: float = 0.15, val_fraction: float = 0.05) -> str:
    """The split of a clip: a stable hash of its name and the seed, not of the clip list."""
    h = hashlib.sha256(f"{seed}:{clip}".encode()).digest()
    u = int.from_bytes(h[:8], "little") / 2.0**64
    if u < test_fraction:
        return "test"
    if u < test_fraction + val_fraction:
        return "val"
    return "train"


def job_seed(seed: int, job: str) -> int:
    """A per-job seed independent of the order in which workers run jobs."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{job}".encode()).digest()[:4], "little")


def resolve_motion_sources(sources: list[str]) -> list[str]:
    """Expand folders into motion files; 'builtin' into every built-in motion name."""
    from egovip.motion import MOTION_SUFFIXES, find_motion_files, list_builtin

    names = [n for n, _ in list_builtin()]
    out: list[str] = []
    for s in sources:
        p = Path(s)
        if s == "builtin":
            out += names
        elif p.is_dir():
            files = find_motion_files(p)
            if not files:
                raise InputError(p, f"no motion files ({', '.join(MOTION_SUFFIXES)}) in this folder")
            out += [str(f) for f in files]
        elif p.exists() or s in names:
            out.append(s)
        else:
            raise InputError(s, f"neither a folder, a motion file nor a built-in motion ({', '.join(names)})")
    # Keep order, drop duplicates.
    return list(dict.fromkeys(out))


def clip_name(source: str) -> str:
    return Path(source).stem if Path(source).suffix else source


def _jobs(sources: list[str], cfg: DatasetConfig) -> list[dict]:
    jobs = []
    for src in sources:
        clip = clip_name(src)
        split = split_of(clip, cfg.seed, cfg.test_fraction, cfg.val_fraction)
        if split not in cfg.splits:
            continue
        for b in range(cfg.first_body, cfg.first_body + cfg.bodies_per_clip):
            for mirrored in (False, True) if cfg.mirror else (False,):
                name = f"{clip}__b{b}" + ("__m" if mirrored else "")
                jobs.append(dict(job=name, clip=clip, source=src, split=split, body=b,
                                 mirrored=mirrored, seed=job_seed(cfg.seed, name)))
    return jobs


def _run_job(args: tuple[dict, dict, str]) -> dict:
    """One job in a worker: synthesise, write into a temporary folder, then publish."""
    job, cfg_dict, out_str = args
    from egovip.motion import load_any
    from egovip.sim.synth import SynthConfig, simulate, write_detector_samples, write_sequence_npz

    cfg = DatasetConfig(**cfg_dict)
    out = Path(out_str)
    marker = out / "done" / f"{job['job']}.json"
    if marker.exists():
        return json.loads(marker.read_text())
    # The motion's own seed (built-in motions vary with it) is the clip's, so the mirrored copy
    # is the exact mirror image of the original; the body and everything else follow the job.
    motion = load_any(job["source"], seconds=cfg.seconds, seed=job_seed(cfg.seed, job["clip"]))
    if cfg.seconds is not None:
        motion = motion.slice(0, int(round(cfg.seconds * motion.fps)))
    if job["mirrored"]:
        motion = motion.mirrored()
    scfg = SynthConfig(seconds=cfg.seconds, seed=job["seed"], imus=cfg.imus,
                       image_format=cfg.image_format, shape_ranges=cfg.shape_ranges)
    stride = cfg.image_stride
    image_frames = range(0, motion.n_frames, stride) if stride > 0 else range(0)

    det_dir = out / "detector" / job["split"] / job["job"]
    tmp_det = det_dir.with_name(det_dir.name + ".partial")
    if tmp_det.exists():
        shutil.rmtree(tmp_det)
    tmp_det.mkdir(parents=True)
    samples: list[dict] = []

    def on_frame(t: int, frame) -> None:
        samples.extend(write_detector_samples(tmp_det, t, frame, cfg.image_format))

    seq = simulate(motion, scfg, image_frames=set(image_frames), on_frame=on_frame)
    seq_path = out / "sequences" / job["split"] / f"{job['job']}.npz"
    seq_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_seq = seq_path.with_suffix(".partial.npz")
    write_sequence_npz(tmp_seq, seq)
    if samples:
        keys = samples[0].keys()
        np.savez_compressed(tmp_det / "labels.npz",
                            **{k: np.stack([np.asarray(s[k]) for s in samples]) for k in keys})
    if det_dir.exists():
        shutil.rmtree(det_dir)
    tmp_det.replace(det_dir)
    tmp_seq.replace(seq_path)
    info = dict(job, frames=seq.n_frames, images=len(samples),
                visible_fraction=float(np.mean(seq.groundtruth["visibility"] == 0)))
    marker.parent.mkdir(parents=True, exist_ok=True)
    tmp_marker = marker.with_suffix(".tmp")
    tmp_marker.write_text(json.dumps(info))
    tmp_marker.replace(marker)
    return info


def build_dataset(sources: list[str], out: Path, cfg: DatasetConfig) -> dict:
    """Build (or resume) a training set; returns a summary (jobs, frames, images per split)."""
    from tqdm import tqdm

    if cfg.first_body < 0:
        raise InputError("first_body", f"must be >= 0, got {cfg.first_body}")
    if cfg.bodies_per_clip < 1:
        raise InputError("bodies_per_clip", f"must be >= 1, got {cfg.bodies_per_clip}")
    from egovip.body.anny_model import check_shape_ranges

    ranges = check_shape_ranges(cfg.shape_ranges, "--shape-range")
    cfg = dataclasses.replace(cfg, shape_ranges={k: list(v) for k, v in ranges.items()} or None)
    unknown = sorted(set(cfg.splits) - set(SPLITS))
    if unknown or not cfg.splits:
        raise InputError("splits", f"must be some of {', '.join(SPLITS)}, "
                         f"got {', '.join(cfg.splits) or 'none'}")
    sources = resolve_motion_sources(sources)
    if cfg.max_clips is not None:
        sources = sources[: cfg.max_clips]
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(sources, cfg)
    manifest = out / "dataset.json"
    cfg_dict = dataclasses.asdict(cfg)
    # The clips this run builds; a resumed or extended folder keeps the ones built before
    # (another --splits or --first-body into the same folder adds to it).
    clips = {clip_name(s): dict(source=s, split=split_of(clip_name(s), cfg.seed,
                                                         cfg.test_fraction, cfg.val_fraction))
             for s in sources}
    clips = {c: v for c, v in clips.items() if v["split"] in cfg.splits}
    if manifest.exists():
        old = load_json(manifest, "dataset manifest")
        old_seed = old.get("config", {}).get("seed") if isinstance(old, dict) else None
        if old_seed != cfg.seed:
            raise InputError(manifest, f"this folder was built with seed {old_seed}, "
                             f"not {cfg.seed}; use another --out")
        old_ranges = old.get("config", {}).get("shape_ranges")
        if old_ranges != cfg.shape_ranges:
            raise InputError(manifest, f"this folder was built with shape ranges {old_ranges}, "
                             f"not {cfg.shape_ranges}; use another --out")
        clips = {**old.get("clips", {}), **clips}
    from egovip.rig.headset import default_rig

    manifest.write_text(json.dumps(dict(
        format="egovip-dataset", version=1, config=cfg_dict,
        rig=default_rig(imus=cfg.imus).to_dict(), clips=clips,
    ), indent=2))
    todo = [j for j in jobs if not (out / "done" / f"{j['job']}.json").exists()]
    log.info("%d jobs, %d already done", len(jobs), len(jobs) - len(todo))
    args = [(j, cfg_dict, str(out)) for j in todo]
    results = []
    if cfg.workers > 1 and len(args) > 1:
        results = _run_pool(args, cfg.workers, out)
    else:
        for a in tqdm(args, desc="dataset"):
            results.append(_run_job(a))
    done = [json.loads(p.read_text()) for p in sorted((out / "done").glob("*.json"))]
    summary: dict = {"jobs": len(done), "splits": {}}
    for s in SPLITS:
        rows = [d for d in done if d["split"] == s]
        summary["splits"][s] = dict(jobs=len(rows), clips=len({d["clip"] for d in rows}),
                                    frames=sum(d["frames"] for d in rows),
                                    images=sum(d["images"] for d in rows))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _run_pool(args: list[tuple[dict, dict, str]], workers: int, out: Path, rounds: int = 3) -> list[dict]:
    """Run jobs in worker processes. A worker that dies (killed, out of memory, a crash in a
    native library) breaks the pool instead of hanging it: the jobs without a marker are then
    run again in a new pool, up to ``rounds`` times."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from tqdm import tqdm

    results: list[dict] = []
    bar = tqdm(total=len(args), desc="dataset")
    pending = list(args)
    for attempt in range(rounds):
        try:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init) as pool:
                futures = [pool.submit(_run_job, a) for a in pending]
                for f in as_completed(futures):
                    results.append(f.result())
                    bar.update(1)
            pending = []
            break
        except BrokenProcessPool:
            pending = [a for a in pending if not (out / "done" / f"{a[0]['job']}.json").exists()]
            log.warning("a dataset worker died; %d jobs left, retrying (round %d of %d)",
                        len(pending), attempt + 2, rounds)
    bar.close()
    if pending:
        raise InputError(out, f"{len(pending)} jobs failed because their worker process died "
                         f"(first: {pending[0][0]['job']}); run the command again to resume")
    return results


def _worker_init() -> None:
    # One BLAS/torch thread per worker: the workers are the parallelism.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
