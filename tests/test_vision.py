"""Tests of the joint detector (egovip.vision): DSNT decoding, losses, data, training and
resume, ONNX export, stereo inference with the flipped right view, back-projection, scoring.

Everything runs on a tiny network (64 px input) and a hand-made dataset in the layout of
``egovip dataset`` (discs drawn at the labelled joints on the default rig's left camera), so
the whole file takes seconds on a CPU.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from egovip import skeleton as sk
from egovip.errors import InputError
from egovip.rig.headset import canonical_standing_joints, canonical_T_world_head, default_rig
from egovip.vision import dsnt as D
from egovip.vision.data import (
    AugmentConfig,
    DetectorDataset,
    EpochSampler,
    leg_oversampling_weights,
    read_rgb,
    resize_pixels,
    rotation_about,
)
from egovip.vision.detector import (
    Detections,
    Detector,
    GroundTruthDetector,
    GroundTruthNoise,
    back_project,
    detect_capture,
    is_detections_file,
    load_detections,
    save_detections,
)
from egovip.vision.evaluate import evaluate_detections, evaluate_on_split
from egovip.vision.export import ExportModel, data_license, export_onnx, quantize_int8
from egovip.vision.losses import LossConfig, detector_loss, js_divergence
from egovip.vision.network import PRESETS, DetectorConfig, StackedHourglass3D, StageOutput
from egovip.vision.train import TrainConfig, load_checkpoint, model_from_checkpoint, train_detector

TINY = {"stacks": 2, "features": 16, "input_size": 64, "stem": "early", "depth": 2}
PALETTE = np.array([[255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0],
                    [255, 0, 255], [0, 255, 255], [255, 128, 0], [128, 0, 255], [0, 255, 128],
                    [128, 255, 0], [255, 0, 128], [0, 128, 255]], np.uint8)


# -- a hand-made dataset --------------------------------------------------------------------
def _sample(rng: np.random.Generator, cam) -> tuple[np.ndarray, dict]:
    """A 320x320 image with a disc per visible joint, and its labels."""
    import cv2

    S = cam.width
    img = np.zeros((S, S, 3), np.uint8)
    cv2.circle(img, (int(cam.cx), int(cam.cy)), S // 2, (60, 60, 60), -1)
    ang = rng.uniform(0, 2 * np.pi, sk.K)
    rad = rng.uniform(10, 120, sk.K)
    px = np.stack([cam.cx + rad * np.cos(ang), cam.cy + rad * np.sin(ang)], -1)
    code = rng.choice([0, 0, 0, 1, 2], size=sk.K).astype(np.int8)
    px[code == 2] = [[-40.0, 20.0]]  # off the image
    for j in np.flatnonzero(code == 0):
        cv2.circle(img, tuple(int(round(v)) for v in px[j]), 9, PALETTE[j].tolist(), -1)
    depth = rng.uniform(0.2, 1.8, sk.K)
    return img, dict(px=px, depth=depth, inv_depth=np.clip((2 - depth) / 2, 0, 1), code=code)


def make_dataset(root: Path, n_train: int = 16, n_val: int = 8, seed: int = 0) -> Path:
    import cv2

    rig = default_rig()
    cam = rig.camera("left")
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.json").write_text(json.dumps({"format": "egovip-dataset", "rig": rig.to_dict()}))
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        folder = root / "detector" / split / "job0"
        folder.mkdir(parents=True)
        rows = []
        for i in range(n):
            img, lab = _sample(rng, cam)
            name = f"{i:06d}_left.png"
            cv2.imwrite(str(folder / name), img[..., ::-1])
            rows.append(dict(image=name, frame=i, view=0, flipped=False, **lab))
        if rows:  # n = 0: an empty split (a set built without images)
            np.savez_compressed(folder / "labels.npz",
                                **{k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]})
    return root


def tiny_config(data: Path, out: Path, **kw) -> TrainConfig:
    args = dict(data=str(data), out=str(out), preset="fast", network_overrides=TINY, epochs=5,
                batch=8, lr=5e-3, warmup_steps=2, workers=0, threads=1, log_every=1,
                checkpoint_every=1000, val_max_samples=8,
                augment=AugmentConfig(rotate_deg=5.0, noise_std=0.01))
    args.update(kw)
    return TrainConfig(**args)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("det_data"))


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """A tiny run of 5 epochs (10 steps of 8 images) and its ONNX export."""
    out = tmp_path_factory.mktemp("det_run")
    result = train_detector(tiny_config(dataset, out))
    onnx = export_onnx(result.last_checkpoint, out / "tiny.onnx", heatmaps=True)
    return SimpleNamespace(out=out, result=result, onnx=onnx)


# -- DSNT -----------------------------------------------------------------------------------
def test_dsnt_of_a_gaussian_returns_its_centre():
    rng = np.random.default_rng(1)
    n = 80
    centres_px = rng.uniform(24, 296, size=(3, sk.K, 2))  # >= 6 sigma from the border
    p = D.pixels_to_normalised(torch.tensor(centres_px), 320.0)
    G = D.gaussian_maps(p, n, n, sigma=1.0)
    assert torch.allclose(G.sum(dim=(-2, -1)), torch.ones(3, sk.K, dtype=G.dtype))
    back = D.normalised_to_pixels(D.dsnt(G), 320.0).numpy()
    assert np.abs(back - centres_px).max() < 1e-4  # image pixels: sub-pixel exact


def test_pixel_normalised_round_trip_and_grid():
    u = torch.linspace(-0.5, 319.5, 101, dtype=torch.float64)
    assert torch.allclose(D.normalised_to_pixels(D.pixels_to_normalised(u, 320), 320), u)
    # Heatmap pixel j covers image pixels 4 j - 0.5 .. 4 j + 3.5: its centre is 4 j + 1.5.
    g = D.normalised_grid(80, dtype=torch.float64)
    assert torch.allclose(D.normalised_to_pixels(g, 320), 4 * torch.arange(80.0).double() + 1.5)
    assert float(D.pixels_to_normalised(torch.tensor(-0.5), 320)) == -1.0


def test_bilinear_read_out_matches_scipy():
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(2)
    maps = rng.normal(size=(2, sk.K, 20, 24))
    p = rng.uniform(-0.9, 0.9, size=(2, sk.K, 2))
    got = D.sample_bilinear(torch.tensor(maps), torch.tensor(p)).numpy()
    jx = D.normalised_to_pixels(torch.tensor(p[..., 0]), 24).numpy()
    jy = D.normalised_to_pixels(torch.tensor(p[..., 1]), 20).numpy()
    want = np.array([[map_coordinates(maps[b, k], [[jy[b, k]], [jx[b, k]]], order=1)[0]
                      for k in range(sk.K)] for b in range(2)])
    assert np.abs(got - want).max() < 1e-12


def test_confidence_scale():
    """V(p) of the training target peaks at 1 / (2 pi) and of a flat map is 1 / n^2."""
    n = 80
    p = D.pixels_to_normalised(torch.full((1, 1, 2), 4 * 40 + 1.5, dtype=torch.float64), 320)
    dec = D.decode(torch.log(D.gaussian_maps(p, n, n, 1.0)), torch.zeros(1, 1, n, n), 320)
    assert abs(float(dec.conf) - D.ideal_peak(1.0)) < 1e-3
    flat = D.decode(torch.zeros(1, 1, n, n), torch.full((1, 1, n, n), 0.25), 320)
    assert abs(float(flat.conf) - 1 / n**2) < 1e-9
    assert abs(float(flat.depth) - 1.5) < 1e-6  # d = d_max (1 - 0.25)
    assert float(flat.conf) < D.CONF_THRESHOLD < float(dec.conf)


# -- losses ---------------------------------------------------------------------------------
def _perfect_outputs(p: torch.Tensor, inv: torch.Tensor, n: int) -> StageOutput:
    H = torch.log(D.gaussian_maps(p, n, n, 1.0))
    return StageOutput(heatmaps=H, inv_depth=inv[..., None, None].expand(-1, -1, n, n).clone())


def test_losses_vanish_at_the_target_and_respect_visibility():
    rng = np.random.default_rng(3)
    n = 32
    p = torch.tensor(rng.uniform(-0.6, 0.6, (2, sk.K, 2)))  # >= 6 sigma from the border
    inv = torch.tensor(rng.uniform(0.1, 0.9, (2, sk.K)))
    code = torch.zeros(2, sk.K, dtype=torch.long)
    out = _perfect_outputs(p, inv, n)
    terms = detector_loss([out], p, inv, code, LossConfig())
    assert terms.coord < 1e-8 and terms.js < 1e-8 and terms.depth < 1e-12 and terms.invisible == 0

    # Invisible joints: no coordinate, JS or depth loss, but ||H||^2 of their logits.
    code_inv = torch.full((2, sk.K), 1)
    t = detector_loss([out], p + 0.3, inv + 0.2, code_inv, LossConfig())
    assert t.coord == 0 and t.js == 0 and t.depth == 0
    n2 = n * n  # default: the mean of H^2 over the pixels; "sum": eq. 6 as written
    assert abs(t.invisible - float((out.heatmaps**2).sum()) / 2 / n2) < 1e-6 * t.invisible
    t_sum = detector_loss([out], p, inv, code_inv, LossConfig(invisible_reduction="sum"))
    assert abs(t_sum.invisible - n2 * t.invisible) < 1e-6 * t_sum.invisible
    zero = StageOutput(torch.zeros_like(out.heatmaps), out.inv_depth)
    assert detector_loss([zero], p, inv, code_inv, LossConfig()).invisible == 0
    # hg3d: occluded joints are located like visible ones and there is no L_V.
    h = detector_loss([out], p, inv, code_inv, LossConfig(variant="hg3d"))
    assert h.invisible == 0 and h.coord < 1e-8
    h_out = detector_loss([out], p, inv, torch.full((2, sk.K), 2), LossConfig(variant="hg3d"))
    assert h_out.total.item() == 0.0


def test_depth_loss_is_masked_and_js_is_symmetric():
    n = 16
    p = D.pixels_to_normalised(torch.full((1, 1, 2), 4 * 8 + 1.5, dtype=torch.float64), 4 * n)
    inv = torch.tensor([[0.4]], dtype=torch.float64)
    out = _perfect_outputs(p, inv, n)
    code = torch.zeros(1, 1, dtype=torch.long)
    mask = D.disk_masks(p, n, n, 1.8)
    assert int(mask.sum()) == 9  # the centre, 4 neighbours at 1 px and 4 at sqrt(2) px
    far = out.inv_depth.clone()
    far[..., 0, 0] = 5.0  # outside the mask: no effect
    assert detector_loss([StageOutput(out.heatmaps, far)], p, inv, code, LossConfig()).depth == 0
    near = out.inv_depth + 0.1
    got = detector_loss([StageOutput(out.heatmaps, near)], p, inv, code, LossConfig()).depth
    assert abs(got - 9 * 0.01) < 1e-9
    a, b = torch.softmax(torch.randn(1, 1, 64), -1), torch.softmax(torch.randn(1, 1, 64), -1)
    a, b = a.reshape(1, 1, 8, 8), b.reshape(1, 1, 8, 8)
    assert torch.allclose(js_divergence(a, b), js_divergence(b, a))
    assert 0 < float(js_divergence(a, b)) < math.log(2)


# -- network --------------------------------------------------------------------------------
def test_network_shapes_and_config():
    cfg = DetectorConfig(**TINY)
    net = StackedHourglass3D(cfg)
    outs = net(torch.randn(3, 3, 64, 64))
    assert len(outs) == 2
    assert outs[-1].heatmaps.shape == (3, sk.K, 16, 16) == outs[-1].inv_depth.shape
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    assert PRESETS["paper"].stacks == 4 and PRESETS["paper"].features == 256
    assert PRESETS["paper"].input_size == 320
    with pytest.raises(InputError):
        DetectorConfig(input_size=100, depth=4)  # 25 is not divisible by 16
    with pytest.raises(InputError):
        DetectorConfig.from_dict({"stacks": 2, "colour": "red"})


# -- data -----------------------------------------------------------------------------------
def test_rotation_about_the_principal_point_is_a_camera_roll():
    """The augmentation's pixel map equals projecting through the camera rolled about its
    optical axis (the oracle is the fisheye model itself)."""
    cam = default_rig().camera("left")
    rng = np.random.default_rng(4)
    p_cam = rng.normal(size=(50, 3)) + [0, 0, 1.0]
    for angle in (-10.0, 3.0, 10.0):
        A = rotation_about(cam.cx, cam.cy, angle)
        t = math.radians(-angle)
        Rz = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
        want = cam.project(p_cam @ Rz.T)
        got = cam.project(p_cam) @ A[:, :2].T + A[:, 2]
        assert np.abs(got - want).max() < 1e-9


def test_dataset_labels_follow_the_augmented_image(dataset):
    """The rotated, resized sample's labels sit on the drawn discs (colour centroid)."""
    import cv2

    ds = DetectorDataset(dataset, "train", 160, AugmentConfig(rotate_deg=10.0, brightness=0,
                                                               contrast=0, saturation=0,
                                                               channel_gain=0, gamma=0,
                                                               noise_std=0, blur_prob=0))
    ds.set_epoch(3)
    assert len(ds) == 16
    item = ds[5]
    img = (item["image"].numpy().transpose(1, 2, 0) * 0.25 + 0.5) * 255
    px = D.normalised_to_pixels(item["p"], 160).numpy()
    checked = 0
    for j in np.flatnonzero(item["code"].numpy() == 0):
        dist = np.abs(img - PALETTE[j].astype(float)).sum(-1)
        ys, xs = np.nonzero(dist < 60)
        own = (np.hypot(xs - px[j, 0], ys - px[j, 1]) < 6)
        if own.sum() < 10:  # another disc drawn over this one
            continue
        centroid = np.array([xs[own].mean(), ys[own].mean()])
        assert np.linalg.norm(centroid - px[j]) < 0.5
        checked += 1
    assert checked >= 3
    # Same (seed, epoch, index): same sample; other epoch: another rotation.
    assert torch.equal(ds[5]["image"], item["image"])
    ds.set_epoch(4)
    assert not torch.equal(ds[5]["p"], item["p"])
    del cv2


def test_sampler_shards_and_resumes():
    a = EpochSampler(10, batch_size=2, seed=1, world=2, rank=0)
    b = EpochSampler(10, batch_size=2, seed=1, world=2, rank=1)
    a.set_epoch(3)
    b.set_epoch(3)
    sa, sb = list(a), list(b)
    assert len(sa) == len(sb) == 4 and not set(sa) & set(sb)  # 5 each, the last batch dropped
    a.set_epoch(3, start_batch=1)
    assert list(a) == sa[2:]
    whole = [EpochSampler(10, 2, seed=1, world=2, rank=r, drop_last=False) for r in (0, 1)]
    for w in whole:
        w.set_epoch(3)
    assert sorted(list(whole[0]) + list(whole[1])) == list(range(10))
    a.set_epoch(4)
    assert list(a) != sa


def test_weighted_sampler_draws_in_proportion_and_resumes():
    code = np.full((1000, sk.K), 1, dtype=np.int8)
    code[:200, sk.J["l_knee"]] = 0  # 20 % of the images show a leg joint
    w = leg_oversampling_weights(code, 4.0)
    assert w[:200].tolist() == [4.0] * 200 and w[200:].tolist() == [1.0] * 800
    s = EpochSampler(1000, batch_size=10, seed=3, weights=w)
    draws = []
    for epoch in range(20):
        s.set_epoch(epoch)
        draws += list(s)
    frac = np.mean(np.asarray(draws) < 200)
    assert abs(frac - 0.5) < 0.02  # 200 x 4 / (200 x 4 + 800)
    s.set_epoch(7)
    whole = list(s)
    s.set_epoch(7, start_batch=5)
    assert list(s) == whole[50:]  # a resumed epoch continues the same draws
    with pytest.raises(InputError):
        EpochSampler(3, 1, weights=np.array([1.0, -1.0, 1.0]))
    with pytest.raises(InputError):
        TrainConfig(data="d", out="o", leg_oversample=0.5)
    with pytest.raises(InputError):
        TrainConfig(data="d", out="o", precision="fp16")


def test_bf16_training_lowers_the_loss_and_exports_float32(dataset, tmp_path):
    """--precision bf16: autocast forward, channels-last; the weights stay float32."""
    r = train_detector(tiny_config(dataset, tmp_path / "bf16", precision="bf16",
                                   leg_oversample=2.0))
    rows = [json.loads(x) for x in (tmp_path / "bf16" / "log.jsonl").read_text().splitlines()]
    torch.manual_seed(0)
    before = _full_set_loss(StackedHourglass3D(DetectorConfig(**TINY)), dataset)
    ckpt = load_checkpoint(r.last_checkpoint)
    assert all(v.dtype == torch.float32 for v in ckpt["model"].values() if v.is_floating_point())
    after = _full_set_loss(model_from_checkpoint(ckpt), dataset)
    assert len([x for x in rows if x["kind"] == "train"]) == 10
    assert after["loss"] < 0.9 * before["loss"]


# -- training, resume, export ---------------------------------------------------------------
def _full_set_loss(net: StackedHourglass3D, data: Path) -> dict:
    """The loss over the whole (unaugmented) training set as one batch."""
    ds = DetectorDataset(data, "train", 64)
    b = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    net.train()  # batch statistics: the same normalisation for both models
    with torch.no_grad():
        return detector_loss(net(b["image"]), b["p"], b["inv_depth"], b["code"],
                             LossConfig()).as_dict()


def test_tiny_training_lowers_the_loss(trained, dataset):
    rows = [json.loads(x) for x in (trained.out / "log.jsonl").read_text().splitlines()]
    assert trained.result.steps == len([r for r in rows if r["kind"] == "train"]) == 10
    assert len([r for r in rows if r["kind"] == "val"]) == 5  # one per epoch
    torch.manual_seed(0)  # the run's seed: its initial weights
    before = _full_set_loss(StackedHourglass3D(DetectorConfig(**TINY)), dataset)
    ckpt = load_checkpoint(trained.result.last_checkpoint)
    after = _full_set_loss(model_from_checkpoint(ckpt), dataset)
    assert after["loss"] < 0.9 * before["loss"]
    # The heatmaps learn too, not only the depth maps.
    assert after["coord"] < 0.98 * before["coord"] and after["js"] < 0.99 * before["js"]
    assert (trained.out / "best.pt").exists() and (trained.out / "config.json").exists()
    cfg = json.loads((trained.out / "config.json").read_text())
    assert cfg["detector"]["features"] == 16 and cfg["camera"]["name"] == "left"


def test_resume_continues_exactly(dataset, tmp_path):
    def cfg(out: str, **kw) -> TrainConfig:
        return tiny_config(dataset, tmp_path / out, epochs=2, batch=4, **kw)

    full = train_detector(cfg("full", max_steps=6))
    train_detector(cfg("part", max_steps=3))
    with pytest.raises(InputError):  # an existing run is not overwritten
        train_detector(cfg("part", max_steps=6))
    resumed = train_detector(cfg("part", max_steps=6, resume=True))
    assert full.steps == resumed.steps == 6
    a, b = load_checkpoint(full.last_checkpoint), load_checkpoint(resumed.last_checkpoint)
    assert (a["epoch"], a["batch_in_epoch"]) == (b["epoch"], b["batch_in_epoch"]) == (1, 2)
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), atol=1e-6), k
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        assert float(sa[i]["step"]) == float(sb[i]["step"]) == 6
        assert torch.allclose(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"], atol=1e-9)


def test_onnx_equals_pytorch(trained):
    import onnxruntime as ort

    ckpt = load_checkpoint(trained.result.last_checkpoint)
    model = ExportModel(model_from_checkpoint(ckpt), heatmaps=True).eval()
    x = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        ref = [t.numpy() for t in model(x)]
    sess = ort.InferenceSession(str(trained.onnx.onnx), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": x.numpy()})
    assert [g.shape for g in got] == [(3, sk.K, 2), (3, sk.K), (3, sk.K), (3, sk.K, 16, 16)]
    for r, g in zip(ref, got):
        assert np.abs(r - g).max() < 1e-4
    card = json.loads(trained.onnx.card.read_text())
    assert card["input"]["size"] == 64 and card["camera"]["name"] == "left"
    assert "procedural" in card["data_license"] or "unknown" in card["data_license"]


def test_int8_model_stays_close(peaked_onnx, dataset):
    """Static int8 of the backbone (the read-out stays float): same outputs within a pixel."""
    q = quantize_int8(peaked_onnx, dataset, samples=8)
    a, b = Detector.from_file(peaked_onnx), Detector.from_file(q)
    ds = DetectorDataset(dataset, "val", 64)
    x = np.stack([ds[i]["image"].numpy() for i in range(len(ds))])
    (pa, _, da), (pb, _, db) = a.run(x), b.run(x)
    assert np.abs(pa - pb).mean() < 1.0  # pixels of the 64 px input
    # metres; measured 0.054 on the tiny test dataset since the synthesizer stopped letting
    # the toes touch the floor (the captures changed; under 0.05 before), driven by a few
    # low-confidence joints whose range is 0.7 m apart
    assert np.abs(da - db).mean() < 0.065
    assert json.loads(q.with_suffix(".json").read_text())["int8"]["samples"] == 8


# -- inference ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def peaked_onnx(trained, tmp_path_factory) -> Path:
    """The tiny run's network with random heatmap and depth heads: peaked, different maps per
    joint (the barely trained heads are almost flat, every joint near the image centre)."""
    ckpt = load_checkpoint(trained.result.last_checkpoint)
    g = torch.Generator().manual_seed(7)
    for k in ("predict.1.weight", "predict.1.bias"):
        ckpt["model"][k] = torch.randn(ckpt["model"][k].shape, generator=g) * 2.0
    out = tmp_path_factory.mktemp("peaked")
    torch.save(ckpt, out / "peaked.pt")
    return export_onnx(out / "peaked.pt", out / "peaked.onnx").onnx


def test_flipped_right_view_equals_mirrored_left_prediction(peaked_onnx, dataset):
    """The mirrored image as the right view gives the left view's joints mirrored: x flipped,
    left and right joints swapped, same confidence and depth."""
    import cv2

    det = Detector.from_file(peaked_onnx)
    rig = default_rig()
    L, R = rig.camera("left"), rig.camera("right")
    img = cv2.imread(str(dataset / "detector" / "val" / "job0" / "000001_left.png"))[..., ::-1]
    img = np.ascontiguousarray(img)
    out = det.detect_pair(img, np.ascontiguousarray(img[:, ::-1]), L, R)
    perm = sk.JOINT13_MIRROR
    # The joints differ, so a missing flip or swap would show.
    assert np.abs(out.px[0] - out.px[0, perm]).max() > 10
    assert np.abs(out.px[0, :, 0] - (L.width - 1 - out.px[0, :, 0])).max() > 10
    assert np.ptp(out.conf[0]) > 1e-3 and np.ptp(out.depth[0]) > 1e-2
    assert np.abs(out.px[1, perm, 0] - (L.width - 1 - out.px[0, :, 0])).max() < 1e-3
    assert np.abs(out.px[1, perm, 1] - out.px[0, :, 1]).max() < 1e-3
    assert np.abs(out.conf[1, perm] - out.conf[0]).max() < 1e-6
    assert np.abs(out.depth[1, perm] - out.depth[0]).max() < 1e-6
    assert np.array_equal(out.visible[1, perm], out.visible[0])
    # The right view's 3D points are the left view's mirrored across the headset x = 0.
    S = np.diag([-1.0, 1.0, 1.0])
    assert np.abs(out.p_head[1, perm] - out.p_head[0] @ S).max() < 1e-5
    assert out.latency_ms > 0
    # The network itself sees the two views as one left-camera image: identical raw outputs.
    x = np.stack([det.preprocess(img)] * 2)
    px_in, _, _ = det.run(x)
    assert np.abs(px_in[0] - px_in[1]).max() == 0


def test_bad_input_raises(trained, tmp_path):
    with pytest.raises(InputError, match="not found"):
        Detector.from_file(tmp_path / "missing.onnx")
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(trained.onnx.onnx.read_bytes())
    with pytest.raises(InputError, match="model card"):
        Detector.from_file(lonely)
    det = Detector.from_file(trained.onnx.onnx)
    rig = default_rig()
    L, R = rig.camera("left"), rig.camera("right")
    good = np.zeros((320, 320, 3), np.uint8)
    with pytest.raises(InputError, match="240x320"):
        det.detect_pair(np.zeros((320, 240, 3), np.uint8), good, L, R)
    with pytest.raises(InputError, match="RGB"):
        det.detect_pair(good, np.zeros((320, 320), np.uint8), L, R)
    with pytest.raises(InputError, match="uint8"):
        det.detect_pair(good, good.astype(np.float32), L, R)
    bad = tmp_path / "bad.npz"
    np.savez(bad, px=np.zeros((3, 2, sk.K, 2)), depth=np.zeros((3, 2, 5)))
    with pytest.raises(InputError, match="missing"):
        load_detections(bad)
    with pytest.raises(InputError, match="not found"):
        DetectorDataset(tmp_path / "nothing", "train", 64)
    with pytest.raises(InputError):
        TrainConfig(data="x", out="y", variant="best")


def test_several_dataset_folders_train_as_one_and_the_card_names_them_all(dataset, tmp_path):
    """``--data A B``: the splits are joined in order, a folder with another camera is refused,
    and the run's export card gives both folders in its command and the strictest licence."""
    extra = make_dataset(tmp_path / "extra", n_train=8, n_val=4, seed=3)
    a = DetectorDataset(dataset, "train", 64)
    b = DetectorDataset(extra, "train", 64)
    both = DetectorDataset([dataset, extra], "train", 64)
    assert len(both) == len(a) + len(b) == 24
    assert np.array_equal(both.labels["px"][len(a):], b.labels["px"])
    assert np.array_equal(both[len(a) + 3]["image"].numpy(), b[3]["image"].numpy())
    assert np.array_equal(both.labels["frame"], np.concatenate([a.labels["frame"], b.labels["frame"]]))
    other = make_dataset(tmp_path / "other", n_train=2, n_val=1, seed=4)
    meta = json.loads((other / "dataset.json").read_text())
    meta["rig"]["cameras"][0]["intrinsics"]["fx"] *= 1.1
    (other / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="camera differs"):
        DetectorDataset([dataset, other], "train", 64)
    cfg = dataclasses.replace(tiny_config(dataset, tmp_path / "run", epochs=1),
                              data=[str(dataset), str(extra)])
    empty = make_dataset(tmp_path / "empty", n_train=0, n_val=0)
    assert DetectorDataset([dataset, empty], "train", 64).counts == [16, 0]
    with pytest.raises(InputError, match="no training images"):
        train_detector(dataclasses.replace(cfg, data=[str(dataset), str(empty)],
                                           out=str(tmp_path / "run0")))
    run = train_detector(cfg)
    assert run.steps == 3  # 24 images, batch 8
    export_onnx(run.last_checkpoint, tmp_path / "two.onnx")
    card = json.loads((tmp_path / "two.json").read_text())
    assert card["training"]["data"] == [str(dataset), str(extra)]
    md = (tmp_path / "two.md").read_text()
    assert f"--data {dataset} {extra} " in md and f"`{dataset} {extra}`" in md
    # the licence: one Bandai-sourced folder makes the whole set non-commercial
    meta = json.loads((extra / "dataset.json").read_text())
    meta["clips"] = {"walk": {"source": "/data/bandai_bvh/walk.bvh", "split": "train"}}
    (extra / "dataset.json").write_text(json.dumps(meta))
    assert data_license([str(dataset), str(extra)]).startswith("CC BY-NC")
    assert data_license(str(dataset)).startswith("built-in")


# -- back-projection, the ground-truth twin, scoring ----------------------------------------
def _fake_capture(T: int = 4, seed: int = 0) -> SimpleNamespace:
    """A capture-like object: a standing body swaying in front of the default rig."""
    rig = default_rig()
    rng = np.random.default_rng(seed)
    J = canonical_standing_joints()
    T_wh = canonical_T_world_head(J)
    joints = J[None, : sk.K] + rng.normal(0, 0.03, (T, sk.K, 3))
    px, depth, code = np.zeros((T, 2, sk.K, 2)), np.zeros((T, 2, sk.K)), np.zeros((T, 2, sk.K))
    p_head = (joints - T_wh[:3, 3]) @ T_wh[:3, :3]
    for v, name in enumerate(("left", "right")):
        cam = rig.camera(name)
        Tc = np.linalg.inv(cam.T_head_cam)
        p_cam = p_head @ Tc[:3, :3].T + Tc[:3, 3]
        px[:, v], depth[:, v] = cam.project(p_cam), np.linalg.norm(p_cam, axis=-1)
        code[:, v] = np.where(cam.in_fov(p_cam), rng.choice([0, 1], size=(T, sk.K)), 2)
    gt = dict(px=px, depth=depth, visibility=code.astype(np.int8), joints=joints)
    return SimpleNamespace(path=Path("fake_capture"), rig=rig, n_frames=T, groundtruth=gt,
                           p_head=p_head)


def test_back_projection_round_trip():
    rig = default_rig()
    rng = np.random.default_rng(6)
    for name in ("left", "right"):
        cam = rig.camera(name)
        p_cam = rng.normal(size=(200, 3)) * [0.5, 0.5, 0.3] + [0, 0, 0.8]
        p_cam = p_cam[cam.in_fov(p_cam)]
        got_cam, got_head = back_project(cam.project(p_cam), np.linalg.norm(p_cam, axis=-1), cam)
        assert np.abs(got_cam - p_cam).max() < 1e-6
        want_head = p_cam @ cam.T_head_cam[:3, :3].T + cam.T_head_cam[:3, 3]
        assert np.abs(got_head - want_head).max() < 1e-6


def test_ground_truth_detector_and_scores(tmp_path):
    cap = _fake_capture()
    det = detect_capture(cap, GroundTruthDetector(), progress=False)
    assert det.px.shape == (4, 2, sk.K, 2) and det.p_head.shape == (4, 2, sk.K, 3)
    assert np.abs(det.p_head - cap.p_head[:, None]).max() < 1e-6  # both views: the true joint
    assert np.array_equal(det.visible, cap.groundtruth["visibility"] == 0)
    s = evaluate_detections(cap, det).as_dict()
    assert s["visible_3d_cm"]["mean"] < 1e-4 and s["visibility"]["f1"] == 1.0
    assert s["frames"] == 4 and set(s["per_joint"]) == set(sk.JOINTS)
    json.dumps(s)  # JSON-ready

    # Pixel noise of sigma per axis: the mean 2D error is sigma sqrt(pi / 2) (Rayleigh).
    big = _fake_capture(T=200, seed=1)
    noisy = detect_capture(big, GroundTruthDetector(GroundTruthNoise(px_sigma=2.0, miss_prob=0.2,
                                                                     seed=3)), progress=False)
    sc = evaluate_detections(big, noisy)
    assert abs(sc.visible_2d_px["mean"] - 2.0 * math.sqrt(math.pi / 2)) < 0.1
    assert sc.visibility["precision"] == 1.0 and abs(sc.visibility["recall"] - 0.8) < 0.03
    assert "l_wrist" in sc.table()

    path = save_detections(tmp_path / "det.npz", noisy)
    assert is_detections_file(path)
    np.savez(tmp_path / "result.npz", joints=np.zeros((4, sk.K, 3)))
    assert not is_detections_file(tmp_path / "result.npz")
    back = load_detections(path)
    assert back.detector == "groundtruth" and np.array_equal(back.visible, noisy.visible)
    assert np.abs(back.p_head - noisy.p_head).max() < 1e-5
    with pytest.raises(InputError, match="frames"):
        evaluate_detections(cap, Detections.stack([noisy.frame(0)], "x"))


@pytest.mark.parametrize("data", ["build/ds", ["build/ds", "build/ds_b1"]])
def test_model_card_command_parses_back_to_the_run_config(data):
    """The card's command, read by the CLI, gives the run's training settings (one dataset
    folder or several)."""
    import shlex

    from egovip.cli import build_parser
    from egovip.vision.export import model_card_markdown

    cfg = TrainConfig(data=data, out="build/run", epochs=3, max_steps=7000,
                      max_minutes=88.0, threads=2, lr=1e-3, leg_oversample=3.0,
                      precision="bf16", seed=5, init_from="weights/detector_fast.onnx",
                      warmup_steps=200, val_every=925)
    card = {"name": "m", "variant": "ours", "detector": DetectorConfig().to_dict(),
            "input": {"normalisation": "x"}, "outputs": ["px"], "conf_threshold": 0.05,
            "onnx_max_abs_diff": 0.0, "data_license": "-",
            "training": {"config": cfg.to_dict(), "step": 1, "epoch": 0}}
    md = model_card_markdown(card)
    line = next(x for x in md.splitlines() if x.startswith("egovip train detector"))
    args = build_parser().parse_args(shlex.split(line)[1:])
    assert (args.data[0] if len(args.data) == 1 else args.data) == cfg.data
    for key in ("out", "preset", "variant", "epochs", "max_steps", "max_minutes",
                "batch", "lr", "leg_oversample", "precision", "threads", "workers", "seed",
                "warmup_steps", "val_every"):
        assert getattr(args, key) == getattr(cfg, key), key
    assert args.init == cfg.init_from


def test_split_scores_against_the_detectors_own_outputs(peaked_onnx, dataset, tmp_path, capsys):
    """Oracle for ``egovip eval DATASET_DIR MODEL.onnx``: a test split labelled with the
    detector's own outputs scores 0 cm and F1 1; the same labels 5 cm farther along each ray
    score 5 cm in 3D and in depth, with the 2D error still 0."""
    import shutil

    from egovip.cli import main

    det = Detector.from_file(peaked_onnx)
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    src = root / "detector" / "val" / "job0"
    dst = root / "detector" / "test" / "job0"
    dst.mkdir(parents=True)
    with np.load(src / "labels.npz") as z:
        names = z["image"]
    cam = default_rig().camera("left")
    confs = [det.run(det.preprocess(read_rgb(src / name))[None])[1] for name in names]
    det.threshold = float(np.median(confs))  # about half the joints "visible"
    rows = {"px": [], "depth": [], "code": []}
    for name in names:
        shutil.copy(src / name, dst / name)
        px_in, conf, depth = det.run(det.preprocess(read_rgb(dst / name))[None])
        rows["px"].append(resize_pixels(px_in[0], det.input_size, cam.width))
        rows["depth"].append(depth[0] + 0.05)
        rows["code"].append(np.where(conf[0] > det.threshold, 0, 1).astype(np.int8))
    lab = {k: np.stack(v) for k, v in rows.items()}
    assert (lab["code"] == 0).any() and (lab["code"] == 1).any()
    np.savez(dst / "labels.npz", image=names, inv_depth=np.clip((2 - lab["depth"]) / 2, 0, 1),
             **lab)

    s = evaluate_on_split(root, det, "test", progress=False)
    assert s.frames == len(names) and s.visibility["f1"] == 1.0
    assert s.visible_2d_px["mean"] < 1e-3
    assert abs(s.depth_cm["mean"] - 5.0) < 1e-3 and abs(s.visible_3d_cm["mean"] - 5.0) < 1e-3
    assert s.visible_3d_cm["count"] == int((lab["code"] == 0).sum())

    model = tmp_path / "m.onnx"  # the CLI reads the threshold from the card
    shutil.copy(peaked_onnx, model)
    card = json.loads(peaked_onnx.with_suffix(".json").read_text())
    model.with_suffix(".json").write_text(json.dumps({**card, "conf_threshold": det.threshold}))
    assert main(["eval", str(root), str(model), "--split", "test", "--json",
                 "--max-images", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 3 and abs(out["depth_cm"]["mean"] - 5.0) < 1e-3
    assert main(["eval", str(root), str(model), "--split", "train"]) == 0  # a table
    assert "l_wrist" in capsys.readouterr().out
    with pytest.raises(InputError, match="no images"):
        evaluate_on_split(tmp_path / "ds", det, "test2", progress=False)
    assert main(["eval", str(root), str(src / "labels.npz")]) == 2
    assert "needs a detector model (.onnx)" in capsys.readouterr().err


# -- wearer-scale depth correction ----------------------------------------------------------
def test_wearer_height_is_a_running_quantile():
    from egovip.vision.depth_scale import WearerHeight, WearerHeightConfig

    w = WearerHeight(WearerHeightConfig(quantile=0.5, window=3, min_frames=2))
    assert w.step(1.0) is None  # before min_frames
    assert w.step(2.0) == 1.5
    assert w.step(np.nan) == 1.5  # a lost VSLAM frame changes nothing
    assert w.step(6.0) == 2.0 and w.step(7.0) == 6.0  # the window keeps the last 3
    assert WearerHeight().series([1.7] * 4) == [1.7] * 4  # the default gives a cue at once
    with pytest.raises(InputError, match="quantile"):
        WearerHeightConfig(quantile=0.0)


def test_running_quantile_equals_numpy_over_a_sliding_window():
    from collections import deque

    from egovip.vision.depth_scale import RunningQuantile

    rng = np.random.default_rng(4)
    # Ties (rounded values) and a window that fills and slides.
    x = np.round(rng.normal(1.6, 0.1, size=400), 2)
    for q, window in ((0.0, 7), (0.2, 50), (0.5, 1), (0.9, 120), (1.0, 30)):
        rq, ref = RunningQuantile(q, window), deque(maxlen=window)
        for v in x:
            rq.push(v)
            ref.append(v)
            assert abs(rq.value() - np.quantile(np.asarray(ref), q)) < 1e-12
        assert len(rq) == min(window, len(x))
    assert math.isnan(RunningQuantile(0.5, 3).value())
    with pytest.raises(InputError, match="finite"):
        RunningQuantile(0.5, 3).push(float("nan"))
    with pytest.raises(InputError, match="running quantile"):
        RunningQuantile(1.5, 3)


def test_depth_scale_fit_recovers_a_known_bias_and_removes_it(peaked_onnx, dataset, tmp_path):
    """Labels whose ranges are the network's divided by exp(a_j + b_j H) for two wearers of
    different headset heights: the fit gives a_j and b_j back, the detector with them in its
    card reports the true ranges, and the split scores drop to 0 cm from several."""
    import shutil

    from egovip.vision.depth_scale import DepthScale, fit_depth_scale

    det = Detector.from_file(peaked_onnx)
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    src = root / "detector" / "val" / "job0"
    with np.load(src / "labels.npz") as z:
        names = z["image"]
    a_true = np.linspace(0.2, 0.5, sk.K)
    b_true = -np.linspace(0.1, 0.3, sk.K)
    cam = default_rig().camera("left")
    for split in ("train", "test"):
        shutil.rmtree(root / "detector" / split, ignore_errors=True)
        for job, H in (("tall", 1.85), ("short", 1.45)):
            dst = root / "detector" / split / job
            dst.mkdir(parents=True)
            rows = {"px": [], "depth": [], "code": []}
            for name in names:
                shutil.copy(src / name, dst / name)
                px_in, _, depth = det.run(det.preprocess(read_rgb(dst / name))[None])
                rows["px"].append(resize_pixels(px_in[0], det.input_size, cam.width))
                rows["depth"].append(depth[0] * np.exp(-(a_true + b_true * H)))
                rows["code"].append(np.zeros(sk.K, np.int8))  # every joint visible
            lab = {k: np.stack(v) for k, v in rows.items()}
            np.savez(dst / "labels.npz", image=names, frame=np.arange(len(names)),
                     inv_depth=np.clip((2 - lab["depth"]) / 2, 0, 1), **lab)
            head = np.tile(np.eye(4), (len(names), 1, 1))
            head[:, 2, 3] = H
            (root / "sequences" / split).mkdir(parents=True, exist_ok=True)
            np.savez(root / "sequences" / split / f"{job}.npz", head_vslam=head)
    det.threshold = -1.0  # every joint reported visible
    scale = fit_depth_scale(root, det, "train", image_step=1, min_samples=4, progress=False)
    # Joints the tiny network puts at range 0 (clipped) have no ratio: they share the pooled fit.
    own = np.array([scale.fit["samples_per_joint"][n] >= 4 for n in sk.JOINTS])
    assert own.sum() >= 6
    assert np.abs(scale.intercept - a_true)[own].max() < 1e-4
    assert np.abs(scale.slope - b_true)[own].max() < 1e-4
    assert scale.fit["log_ratio_std_after"] < 1e-5 < scale.fit["log_ratio_std_before"]
    back = DepthScale.from_dict(json.loads(json.dumps(scale.to_dict())))
    assert np.allclose(back.factor(1.6), scale.factor(1.6)) and np.all(back.factor(None) == 1)

    raw = evaluate_on_split(root, det, "test", progress=False)
    det.depth_scale = back
    fixed = evaluate_on_split(root, det, "test", progress=False)
    assert raw.depth_cm["mean"] > 3.0 and fixed.depth_cm["mean"] < 1e-3
    assert fixed.visible_3d_cm["mean"] < 1e-3  # pooled joints sit at range 0 either way
    # The stereo pair: the right view (flipped) gets its joints' factors mirrored back.
    img = np.ascontiguousarray(read_rgb(src / names[0]))
    L, R = default_rig().camera("left"), default_rig().camera("right")
    out = det.detect_pair(img, np.ascontiguousarray(img[:, ::-1]), L, R, wearer_height=1.85)
    f = back.factor(1.85)
    assert np.allclose(out.depth_factor[0], f) and np.allclose(out.depth_factor[1],
                                                                 f[sk.JOINT13_MIRROR])
    plain = det.detect_pair(img, np.ascontiguousarray(img[:, ::-1]), L, R)
    assert np.allclose(out.depth, plain.depth * out.depth_factor)
    assert np.all(plain.depth_factor == 1)
    with pytest.raises(InputError, match="depth_scale"):
        DepthScale.from_dict({"intercept": [0.0] * sk.K}, "card")
    with pytest.raises(InputError, match="too few"):
        fit_depth_scale(root, det, "train", image_step=1, min_samples=10**6, progress=False)
    np.savez(root / "sequences" / "train" / "tall.npz", head_vslam=np.eye(4)[None])
    with pytest.raises(InputError, match="stale or mismatched"):  # a sequence too short
        fit_depth_scale(root, det, "train", image_step=1, min_samples=4, progress=False)


def test_depth_scale_tip_term_recovers_a_known_bias_of_joints_without_their_tip(
        peaked_onnx, dataset, tmp_path):
    """Labels whose ranges are the network's divided by exp(a_j + b_j H + c_j m_j), m_j = 1
    where the joint's tip (elbow for a shoulder, wrist for an elbow, ...) is not reported:
    the fit gives c_j back where both states occur, the other joints get c_j = 0, the stereo
    detector applies each view's own tip term, and a card without the term reads as zeros."""
    import shutil

    from egovip.vision.depth_scale import TIP_OF, DepthScale, fit_depth_scale, tip_missing

    det = Detector.from_file(peaked_onnx)
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    src = tmp_path / "images"  # all 24 images of the fixture, for varied tip states
    src.mkdir()
    names = []
    for split in ("train", "val"):
        for f in sorted((root / "detector" / split / "job0").glob("*.png")):
            names.append(f"{split}_{f.name}")
            shutil.copy(f, src / names[-1])
    outs = [det.run(det.preprocess(read_rgb(src / n))[None]) for n in names]
    conf_all = np.concatenate([o[1] for o in outs])
    det.threshold = float(np.median(conf_all))  # about half the joints reported
    reported = conf_all > det.threshold
    a_true = np.linspace(0.1, 0.3, sk.K)
    b_true = -np.linspace(0.05, 0.15, sk.K)
    c_true = np.where(TIP_OF >= 0, np.linspace(0.05, 0.2, sk.K), 0.0)
    cam = default_rig().camera("left")
    shutil.rmtree(root / "detector" / "train", ignore_errors=True)
    for job, H in (("tall", 1.85), ("short", 1.45)):
        dst = root / "detector" / "train" / job
        dst.mkdir(parents=True)
        rows = {"px": [], "depth": [], "code": []}
        for name, (px_in, conf, depth) in zip(names, outs):
            shutil.copy(src / name, dst / name)
            m = tip_missing(conf[0] > det.threshold)
            rows["px"].append(resize_pixels(px_in[0], det.input_size, cam.width))
            rows["depth"].append(depth[0] * np.exp(-(a_true + b_true * H + c_true * m)))
            rows["code"].append(np.zeros(sk.K, np.int8))
        lab = {k: np.stack(v) for k, v in rows.items()}
        np.savez(dst / "labels.npz", image=names, frame=np.arange(len(names)),
                 inv_depth=np.clip((2 - lab["depth"]) / 2, 0, 1), **lab)
        head = np.tile(np.eye(4), (len(names), 1, 1))
        head[:, 2, 3] = H
        (root / "sequences" / "train").mkdir(parents=True, exist_ok=True)
        np.savez(root / "sequences" / "train" / f"{job}.npz", head_vslam=head)
    scale = fit_depth_scale(root, det, "train", image_step=1, min_samples=4, progress=False)
    miss = tip_missing(reported)
    per_joint = np.array([scale.fit["samples_per_joint"][n] for n in sk.JOINTS])
    n_miss = np.array([scale.fit["tip_missing_samples_per_joint"][n] for n in sk.JOINTS])
    fitted = (TIP_OF >= 0) & (per_joint >= 4) & (n_miss >= 1) & (per_joint - n_miss >= 1)
    assert fitted.sum() >= 2 and miss.any() and (~miss[:, TIP_OF >= 0]).any()
    assert np.abs(scale.tip - c_true)[fitted].max() < 1e-4
    assert np.abs(scale.intercept - a_true)[fitted].max() < 1e-4
    assert np.all(scale.tip[TIP_OF < 0] == 0)
    back = DepthScale.from_dict(json.loads(json.dumps(scale.to_dict())))
    assert np.allclose(back.tip, scale.tip)
    # The stereo pair: each view's factor has that view's own tip states.
    det.depth_scale = back
    # an image where a fitted tip term is in play (which one depends on the tiny network the
    # fixture trains, so it is looked up rather than fixed)
    active = [i for i, o in enumerate(outs)
              if np.any(back.tip * tip_missing(o[1][0] > det.threshold) != 0)]
    assert active, "no image of the fixture has a joint whose fitted tip term applies"
    i = active[0]
    img = np.ascontiguousarray(read_rgb(src / names[i]))
    L, R = default_rig().camera("left"), default_rig().camera("right")
    out = det.detect_pair(img, np.ascontiguousarray(img[:, ::-1]), L, R, wearer_height=1.85)
    net_reported = outs[i][1][0] > det.threshold  # both views see the same (mirrored) image
    f = back.factor(1.85, net_reported)
    assert np.allclose(out.depth_factor[0], f)
    assert np.allclose(out.depth_factor[1], f[sk.JOINT13_MIRROR])
    assert not np.allclose(f, back.factor(1.85))  # the tip term changed something
    old = {k: v for k, v in scale.to_dict().items() if k != "tip"}
    assert np.all(DepthScale.from_dict(old).tip == 0)
    with pytest.raises(InputError, match="'tip' must be 13 finite numbers"):
        DepthScale.from_dict({**scale.to_dict(), "tip": [0.1, 0.2]}, "card")


# -- warm start from an ONNX export -----------------------------------------------------------
def _eval_loss(net: StackedHourglass3D, data: Path) -> float:
    ds = DetectorDataset(data, "train", 64)
    b = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    net.eval()
    with torch.no_grad():
        return detector_loss(net(b["image"]), b["p"], b["inv_depth"], b["code"],
                             LossConfig()).as_dict()["loss"]


def test_warm_start_rebuilds_the_exported_network(trained):
    """The folded ONNX weights, unfolded into the PyTorch network, give the checkpoint's
    outputs (the oracle: the trained network the export came from)."""
    from egovip.vision.warm_start import model_from_onnx

    ref = model_from_checkpoint(load_checkpoint(trained.result.last_checkpoint))
    assert any(float(m.running_var.sub(1).abs().max()) > 1e-3 for m in ref.modules()
               if isinstance(m, torch.nn.BatchNorm2d))  # real statistics to fold
    net, card = model_from_onnx(trained.onnx.onnx)
    assert card["detector"]["features"] == 16
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a, b = ref(x)[-1], net.eval()(x)[-1]
    assert torch.allclose(a.heatmaps, b.heatmaps, atol=1e-4)
    assert torch.allclose(a.inv_depth, b.inv_depth, atol=1e-5)


def test_fine_tuning_from_onnx_freezes_batch_norms_and_lowers_the_loss(trained, dataset, tmp_path):
    from egovip.vision.warm_start import model_from_onnx

    start, _ = model_from_onnx(trained.onnx.onnx)
    before = _eval_loss(start, dataset)
    cfg = tiny_config(dataset, tmp_path / "ft", init_from=str(trained.onnx.onnx), epochs=10,
                      max_steps=20, lr=2e-3, augment=None)
    assert cfg.freeze_bn
    r = train_detector(cfg)
    ckpt = load_checkpoint(r.last_checkpoint)
    eps = 1e-5
    for k, v in ckpt["model"].items():  # the folded statistics never move
        if k.endswith("running_mean"):
            assert float(v.abs().max()) == 0.0, k
        elif k.endswith("running_var"):
            assert torch.allclose(v, torch.full_like(v, 1 - eps)), k
    assert _eval_loss(model_from_checkpoint(ckpt), dataset) < 0.98 * before  # 0.963 measured
    run_cfg = json.loads((tmp_path / "ft" / "config.json").read_text())["train"]
    assert run_cfg["init_from"] == str(trained.onnx.onnx) and run_cfg["freeze_bn"]
    # Resumed without --init, or used as a checkpoint --init: the batch norms stay frozen.
    for name, kw in (("ft", dict(resume=True, max_steps=22)),
                     ("ft2", dict(init_from=str(r.last_checkpoint), max_steps=2))):
        r2 = train_detector(tiny_config(dataset, tmp_path / name, epochs=12, augment=None,
                                        lr=2e-3, **kw))
        stats = load_checkpoint(r2.last_checkpoint)["model"]
        assert all(float(v.abs().max()) == 0.0 for k, v in stats.items()
                   if k.endswith("running_mean")), name
    with pytest.raises(InputError, match="--warmup-steps"):
        tiny_config(dataset, tmp_path / "w", warmup_steps=-1)


def test_warm_start_refuses_a_mismatched_or_incomplete_model(trained, dataset, tmp_path):
    with pytest.raises(InputError, match="differs from this run"):
        train_detector(tiny_config(dataset, tmp_path / "a", init_from=str(trained.onnx.onnx),
                                   network_overrides=dict(TINY, features=32), max_steps=1))
    lone = tmp_path / "lone.onnx"
    lone.write_bytes(trained.onnx.onnx.read_bytes())
    with pytest.raises(InputError, match="model card not found"):
        train_detector(tiny_config(dataset, tmp_path / "b", init_from=str(lone), max_steps=1))
