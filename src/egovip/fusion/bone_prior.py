"""A body-model prior over the 16 bone lengths: the lengths no camera measures, predicted
from the ones it does (egovip addition to paper 4.3; docs/pipeline.md).

The paper initialises the bone lengths from the body model scaled by the detected spine. One
scale misses most bodies' leg proportions: over anny's random adults the thigh / lower-leg
ratio runs from 0.70 to 1.06 (anny's default body: 0.97), and the downward cameras almost
never see a knee and ankle to measure it. But the proportions are not independent: that
ratio is predicted from the spine, clavicle, pelvis and arm lengths with R^2 = 0.97 over the
training bodies. So :class:`BoneLengthPrior` is a Gaussian over the log bone lengths of the
body model's population (``fit_bone_length_prior``: ``Shape.random`` bodies through anny),
and :meth:`BoneLengthPrior.conditional` is its conditional mean of the unmeasured bones given
the measured ones,

    E[y_u | y_o] = mu_u + S_uo (S_oo + lambda I)^-1 (y_o - mu_o),    y = log lengths,

which is eq. 4's shape fit, linearised in a space where it is a closed form (left and right
bones are equal in every body, so S is singular: lambda = 1e-6 regularises).

``egovip train bone-prior`` writes the shipped ``weights/bone_prior.json``.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egovip import skeleton as sk
from egovip.errors import InputError, load_json

log = logging.getLogger(__name__)

PRIOR_FORMAT = "egovip-bone-length-prior"


def default_bone_prior_path() -> Path:
    return Path(__file__).resolve().parent.parent / "weights" / "bone_prior.json"


@dataclass(frozen=True)
class BoneLengthPrior:
    """Gaussian over log bone lengths (``skeleton.BONES`` order)."""

    mean_log: np.ndarray
    """(16,) mean of log(length / m)."""
    cov_log: np.ndarray
    """(16, 16) covariance of log lengths."""
    bodies: int = 0
    seed: int | None = None
    ridge: float = 1e-6
    spine_from_head: tuple[float, float, float] | None = None
    """(a, b, residual std): spine length ~ a + b H, with H the 90th percentile of the
    headset's height over the floor in a sequence (a stature cue; ``fit_spine_from_head``)."""
    head_quantile: float = 0.9

    def __post_init__(self) -> None:
        n = len(sk.BONES)
        mu, S = np.asarray(self.mean_log, float), np.asarray(self.cov_log, float)
        if mu.shape != (n,) or S.shape != (n, n) or not (np.all(np.isfinite(mu))
                                                         and np.all(np.isfinite(S))):
            raise InputError("bone length prior", f"needs a finite ({n},) mean and ({n}, {n}) "
                             f"covariance, got {mu.shape} and {S.shape}")

    @property
    def mean_lengths(self) -> np.ndarray:
        """(16,) the population's typical lengths, exp(mean log), m."""
        return np.exp(np.asarray(self.mean_log, float))

    def conditional(self, lengths: np.ndarray, known: np.ndarray) -> np.ndarray:
        """(16,) ``lengths`` with every bone not ``known`` replaced by its conditional mean
        given the known ones (all unknown: the population mean)."""
        x = np.asarray(lengths, float)
        k = np.asarray(known, bool) & np.isfinite(x) & (x > 0)
        mu = np.asarray(self.mean_log, float)
        out = np.array(x, dtype=float)
        u = ~k
        if not u.any():
            return out
        if not k.any():
            out[u] = np.exp(mu[u])
            return out
        S = np.asarray(self.cov_log, float)
        S_oo = S[np.ix_(k, k)] + self.ridge * np.eye(int(k.sum()))
        y = np.linalg.solve(S_oo, np.log(x[k]) - mu[k])
        out[u] = np.exp(mu[u] + S[np.ix_(u, k)] @ y)
        return out

    def conditional_on_bone(self, bone: int, length_m: float) -> np.ndarray:
        """(16,) every bone's conditional mean given one bone's length alone: what
        ``conditional`` gives with only ``bone`` known, in closed form (a one-variable
        Gaussian condition is linear in its log value), for per-frame use."""
        mu = np.asarray(self.mean_log, float)
        S = np.asarray(self.cov_log, float)
        if not (np.isfinite(length_m) and length_m > 0):
            return np.exp(mu)
        gain = S[:, bone] / (S[bone, bone] + self.ridge)
        out = np.exp(mu + gain * (math.log(length_m) - mu[bone]))
        out[bone] = length_m
        return out

    def spine_from_head_height(self, head_height_m: float) -> float | None:
        """The expected spine length for a headset height quantile (None: no such model)."""
        if self.spine_from_head is None:
            return None
        a, b, _ = self.spine_from_head
        return float(a + b * head_height_m)

    def to_dict(self) -> dict:
        return {"format": PRIOR_FORMAT, "version": 1, "bones": list(sk.BONES),
                "bodies": self.bodies, "seed": self.seed, "ridge": self.ridge,
                "spine_from_head": (None if self.spine_from_head is None
                                    else [round(float(v), 8) for v in self.spine_from_head]),
                "head_quantile": self.head_quantile,
                "mean_log": np.asarray(self.mean_log, float).round(8).tolist(),
                "cov_log": np.asarray(self.cov_log, float).round(10).tolist()}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def from_file(cls, path: str | Path) -> BoneLengthPrior:
        path = Path(path)
        d = load_json(path, "bone length prior (make one with egovip train bone-prior)")
        if not isinstance(d, dict) or d.get("format") != PRIOR_FORMAT:
            raise InputError(path, f"not a bone length prior (format {PRIOR_FORMAT!r})")
        if d.get("bones") != list(sk.BONES):
            raise InputError(path, f"bones {d.get('bones')} differ from {list(sk.BONES)}")
        try:
            sfh = d.get("spine_from_head")
            if sfh is not None and (len(sfh) != 3 or not np.all(np.isfinite(sfh))):
                raise ValueError("spine_from_head must be 3 finite numbers")
            return cls(mean_log=np.asarray(d["mean_log"], float),
                       cov_log=np.asarray(d["cov_log"], float), bodies=int(d.get("bodies", 0)),
                       seed=d.get("seed"), ridge=float(d.get("ridge", 1e-6)),
                       spine_from_head=None if sfh is None else tuple(float(v) for v in sfh),
                       head_quantile=float(d.get("head_quantile", 0.9)))
        except KeyError as e:
            raise InputError(path, f"missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise InputError(path, f"bad prior fields (mean_log, cov_log, spine_from_head): {e}"
                             ) from None


def prior_from_lengths(lengths: np.ndarray, seed: int | None = None) -> BoneLengthPrior:
    """The Gaussian of the log of (N, 16) sampled bone lengths."""
    L = np.asarray(lengths, float)
    if L.ndim != 2 or L.shape[1] != len(sk.BONES) or len(L) < 2 or np.any(~(L > 0)):
        raise InputError("bone lengths", f"need (N >= 2, {len(sk.BONES)}) positive lengths, "
                         f"got {L.shape}")
    y = np.log(L)
    return BoneLengthPrior(mean_log=y.mean(0), cov_log=np.cov(y, rowvar=False), bodies=len(L),
                           seed=seed)


def sample_bone_lengths(body_model, bodies: int, seed: int = 0,
                        progress: bool = True) -> np.ndarray:
    """(bodies, 16) bone lengths of ``Shape.random`` bodies (the generator's distribution)."""
    from tqdm import tqdm

    from egovip.body import Shape

    rng = np.random.default_rng(seed)
    out = np.empty((bodies, len(sk.BONES)))
    for i in tqdm(range(bodies), desc="bodies", unit="body", disable=not progress):
        out[i] = body_model.rest(Shape.random(rng)).bone_lengths
    return out


def fit_bone_length_prior(body_model, bodies: int = 2000, seed: int = 0,
                          progress: bool = True) -> BoneLengthPrior:
    """The prior of ``bodies`` random anny bodies."""
    return prior_from_lengths(sample_bone_lengths(body_model, bodies, seed, progress), seed)


def fit_spine_from_head(data: str | Path, quantile: float = 0.9) -> tuple[float, float, float]:
    """Least squares ``spine ~ a + b H`` over the training sequences of an ``egovip dataset``
    folder (``sequences/train/*.npz``), H the ``quantile`` of the true headset height over the
    floor (z = 0) in each sequence; returns (a, b, residual std)."""
    files = sorted(Path(data, "sequences", "train").glob("*.npz"))
    if len(files) < 3:
        raise InputError(Path(data, "sequences", "train"), "needs at least 3 training sequences")
    H, L = [], []
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                H.append(np.quantile(z["gt_T_world_head"][:, 2, 3], quantile))
                L.append(z["gt_bone_lengths"][sk.B["spine"]])
        except KeyError as e:
            raise InputError(f, f"missing array {e.args[0]!r}") from None
    A = np.column_stack([H, np.ones(len(H))])
    (b, a), *_ = np.linalg.lstsq(A, np.asarray(L), rcond=None)
    resid = np.asarray(L) - A @ np.array([b, a])
    return float(a), float(b), float(resid.std())
