"""The body-model prior over bone lengths (egovip.fusion.bone_prior) and its use by the
multi-view step."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.fusion.bone_prior import (
    BoneLengthPrior,
    default_bone_prior_path,
    prior_from_lengths,
    sample_bone_lengths,
)

log = logging.getLogger(__name__)
N = len(sk.BONES)
#: What the downward cameras measure: torso and arms.
MEASURED = [sk.B[b] for b in ("spine", "l_clavicle", "r_clavicle", "l_pelvis", "r_pelvis",
                              "l_upper_arm", "r_upper_arm", "l_forearm", "r_forearm")]
LEGS = [sk.B[b] for b in ("l_thigh", "r_thigh", "l_lower_leg", "r_lower_leg")]


def test_conditional_mean_is_the_gaussian_oracle():
    """Log lengths drawn from a known Gaussian: the fitted prior's conditional mean equals
    the true conditional mean, and beats the plain mean."""
    rng = np.random.default_rng(0)
    A = rng.normal(0, 0.05, (N, 4))
    mu = np.log(sk.DEFAULT_BONE_LENGTHS)
    S = A @ A.T + 1e-5 * np.eye(N)
    y = rng.multivariate_normal(mu, S, size=20000)
    prior = prior_from_lengths(np.exp(y), seed=0)
    known = np.zeros(N, bool)
    known[MEASURED] = True
    u = ~known
    test = rng.multivariate_normal(mu, S, size=200)
    err_prior, err_mean = [], []
    for t in test:
        got = prior.conditional(np.exp(t), known)
        y_o = t[known] - mu[known]
        oracle = mu[u] + S[np.ix_(u, known)] @ np.linalg.solve(S[np.ix_(known, known)], y_o)
        np.testing.assert_allclose(np.log(got[u]), oracle, atol=5e-3)
        np.testing.assert_array_equal(got[known], np.exp(t[known]))  # measured bones untouched
        err_prior.append(np.abs(np.log(got[u]) - t[u]).mean())
        err_mean.append(np.abs(mu[u] - t[u]).mean())
    assert np.mean(err_prior) < 0.7 * np.mean(err_mean)
    none = prior.conditional(np.full(N, np.nan), np.zeros(N, bool))
    np.testing.assert_allclose(none, prior.mean_lengths)


def test_conditional_on_one_bone_equals_the_general_conditional():
    """The closed form for one known bone (used per frame with the stature cue's spine)
    gives what ``conditional`` gives with only that bone known, for every bone of the
    shipped prior; a bad length gives the population mean."""
    prior = BoneLengthPrior.from_file(default_bone_prior_path())
    rng = np.random.default_rng(1)
    for b in range(N):
        for length in rng.uniform(0.5, 1.5, 3) * prior.mean_lengths[b]:
            x = np.full(N, np.nan)
            x[b] = length
            known = np.zeros(N, bool)
            known[b] = True
            np.testing.assert_allclose(prior.conditional_on_bone(b, length),
                                       prior.conditional(x, known), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(prior.conditional_on_bone(0, float("nan")), prior.mean_lengths)


def test_prior_file_round_trip_and_bad_files(tmp_path):
    prior = prior_from_lengths(np.exp(np.random.default_rng(1).normal(-1, 0.1, (50, N))))
    back = BoneLengthPrior.from_file(prior.save(tmp_path / "p.json"))
    np.testing.assert_allclose(back.mean_log, prior.mean_log, atol=1e-8)
    np.testing.assert_allclose(back.cov_log, prior.cov_log, atol=1e-9)
    assert back.bodies == 50
    with pytest.raises(InputError, match="not found"):
        BoneLengthPrior.from_file(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="invalid JSON"):
        BoneLengthPrior.from_file(tmp_path / "bad.json")
    d = prior.to_dict()
    d["bones"] = d["bones"][:-1]
    (tmp_path / "bones.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="bones"):
        BoneLengthPrior.from_file(tmp_path / "bones.json")
    with pytest.raises(InputError):
        prior_from_lengths(np.ones((1, N)))


def test_shipped_prior_predicts_the_legs_of_new_random_bodies():
    """Bodies the prior never saw (another seed): the legs predicted from the torso and arms
    are far closer than the paper's model lengths scaled by the spine."""
    from egovip.body import BodyModel

    prior = BoneLengthPrior.from_file(default_bone_prior_path())
    assert prior.bodies >= 1000
    L = sample_bone_lengths(BodyModel.load(), 40, seed=12345, progress=False)
    known = np.zeros(N, bool)
    known[MEASURED] = True
    err_prior, err_scaled = [], []
    for true in L:
        got = prior.conditional(np.where(known, true, np.nan), known)
        scaled = sk.DEFAULT_BONE_LENGTHS * true[sk.B["spine"]] / sk.DEFAULT_BONE_LENGTHS[0]
        err_prior.append(np.abs(got[LEGS] - true[LEGS]).mean())
        err_scaled.append(np.abs(scaled[LEGS] - true[LEGS]).mean())
    log.info("leg lengths of 40 new bodies: prior %.1f mm, scaled model %.1f mm",
             np.mean(err_prior) * 1e3, np.mean(err_scaled) * 1e3)
    assert np.mean(err_prior) < 0.5 * np.mean(err_scaled)
    assert np.mean(err_prior) < 0.012


def test_spine_from_head_height_is_fitted_and_round_trips(tmp_path):
    """A dataset whose spines are an exact linear function of the headset height."""
    import dataclasses

    from egovip.fusion.bone_prior import fit_spine_from_head

    folder = tmp_path / "ds" / "sequences" / "train"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(6):
        H = rng.uniform(1.4, 1.8)
        T = np.tile(np.eye(4), (50, 1, 1))
        T[:, 2, 3] = H - 0.1 * np.linspace(0, 1, 50)  # the 90th percentile is near H
        L = sk.DEFAULT_BONE_LENGTHS.copy()
        L[sk.B["spine"]] = 0.1 + 0.25 * np.quantile(T[:, 2, 3], 0.9)
        np.savez(folder / f"s{i}.npz", gt_T_world_head=T, gt_bone_lengths=L)
    a, b, sd = fit_spine_from_head(tmp_path / "ds")
    assert abs(a - 0.1) < 1e-9 and abs(b - 0.25) < 1e-9 and sd < 1e-9
    prior = dataclasses.replace(prior_from_lengths(np.exp(rng.normal(-1, 0.1, (20, N)))),
                                spine_from_head=(a, b, sd))
    back = BoneLengthPrior.from_file(prior.save(tmp_path / "p.json"))
    assert abs(back.spine_from_head_height(1.6) - 0.5) < 1e-7
    with pytest.raises(InputError):
        fit_spine_from_head(tmp_path / "missing")


def test_hips_move_along_their_rays_to_the_expected_spine():
    """Hips placed 10 % too near (depth shrunk about the headset origin) return to the true
    spine length with gain 1, and part way with the default gain."""
    from egovip.fusion.multiview import MultiViewConfig, MultiViewFusion
    from egovip.rig.headset import default_rig

    X_true = np.zeros((sk.K, 3))
    X_true[sk.J["neck"]] = [0.0, 0.05, -0.15]
    X_true[sk.J["l_hip"]] = [-0.1, 0.1, -0.7]
    X_true[sk.J["r_hip"]] = [0.1, 0.1, -0.7]
    hips = [sk.J["l_hip"], sk.J["r_hip"]]
    spine = np.linalg.norm(X_true[hips].mean(0) - X_true[sk.J["neck"]])
    for gain in (1.0, 0.7):
        fusion = MultiViewFusion(default_rig(), MultiViewConfig(hip_rescale_gain=gain))
        fusion.spine_target_m = spine
        X = X_true.copy()
        X[hips] *= 0.9
        fusion._rescale_hips(X)
        s = np.linalg.norm(X[hips[0]]) / np.linalg.norm(X_true[hips[0]])
        np.testing.assert_allclose(s, 1.0 - (1 - gain) * 0.1 / 0.9 * 0.9, atol=0.02)
        np.testing.assert_allclose(X[sk.J["neck"]], X_true[sk.J["neck"]])
        if gain == 1.0:
            np.testing.assert_allclose(X[hips], X_true[hips], atol=1e-9)
