"""The trainers (models/train): a few steps of each model on a handful of twin frames lower its
loss, and a freshly built network exports to ONNX that the pipeline's own runners load and run.
Needs PyTorch (a development dependency): skipped, with the reason, where it is absent."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs PyTorch (pip install torch==2.13.0); "
                                            "the unit and CI run without it")
pytest.importorskip("onnx", reason="the ONNX export check needs the onnx package")

from models.train import data as D  # noqa: E402


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("twin_data")
    D.build(out, "train", scenes=2, frames=2, stride=10, log=lambda *a: None)
    fs = D.load_frames(out / "train")
    assert len(fs) == 4 and fs.images.shape[1:] == (288, 512, 3)
    assert np.isposinf(fs.depth.astype(np.float32)).any()          # sky is +inf
    return fs


def test_dataset_splits_never_share_seeds() -> None:
    assert len({D.TRAIN_SEED, D.FOCUS_SEED, D.HELDOUT_SEED, D.NAMED_SEED}) == 4


def test_a_run_names_its_scenes_per_seed(tmp_path: Path) -> None:
    for name in ("scene_s1_00000", "scene_s1_00001", "scene_s1_00002", "scene_s3_00000",
                 "scene_s3_00004", "crane_breach", "scene_s2_00000"):
        (tmp_path / f"{name}.npz").write_bytes(b"")
    (tmp_path / "scene_s1_00003.tmp.npz").write_bytes(b"")
    picked = [f.stem for f in D.scene_files(tmp_path, D.parse_per_seed("1:2,3:1"))]
    assert picked == ["scene_s1_00000", "scene_s1_00001", "scene_s3_00000"]
    assert len(D.scene_files(tmp_path)) == 7
    picked = [f.stem for f in D.scene_files(tmp_path, D.parse_per_seed("1:1-3,3:4-9"))]
    assert picked == ["scene_s1_00001", "scene_s1_00002", "scene_s3_00004"]
    with pytest.raises(ValueError, match="--scenes"):
        D.parse_per_seed("1:500,three:5")


@pytest.mark.slow
def test_detector_loss_falls_over_a_few_steps(frames) -> None:
    from models.train import detector as M
    torch.manual_seed(0)
    net = M.TwDet()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3)
    anchors, strides = M.anchor_points(M.INPUT_H, M.INPUT_W)
    rng = np.random.default_rng(0)
    x, tg = M.batch(frames, np.arange(2), rng, augment=False)
    assert sum(len(t["cls"]) for t in tg) > 0
    losses = []
    for _ in range(8):
        loss, _ = M.detection_loss(net.forward_raw(x), anchors, strides, tg)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.slow
def test_depth_loss_falls_over_a_few_steps(frames) -> None:
    from models.train import depth as M
    torch.manual_seed(0)
    net = M.TwDepth()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3)
    imgs, disp, _ = M.prepare(frames)
    x, t = M.to_tensor(imgs[:2]), torch.from_numpy(disp[:2].astype(np.float32))[:, None]
    losses = []
    for _ in range(10):
        loss, _ = M.ssi_loss(net(x), t)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.9 * losses[0], losses


def test_ssi_alignment_recovers_scale_and_shift() -> None:
    from models.train import depth as M
    rng = np.random.default_rng(0)
    t = torch.from_numpy(rng.uniform(0, 1, (2, 1, 8, 8)).astype(np.float32))
    pred = 3.0 * t + 0.5
    loss, _ = M.ssi_loss(pred, t, w_grad=0.0)
    assert float(loss) < 1e-4
    inverted, _ = M.ssi_loss(-3.0 * t + 5.0, t, w_grad=0.0)     # far = large: must cost
    assert float(inverted) > 1.0
    z = rng.uniform(5, 100, (16, 16)).astype(np.float32)
    assert M.absrel_aligned(2.0 / z + 0.1, z) < 1e-6
    assert M.absrel_aligned(-2.0 / z + 1.0, z) == 1.0                # inverted scores worst


def test_foreground_weight_counts_the_box_pixels_more() -> None:
    """A uniform weight is the plain loss; an error confined to the weighted box costs more
    than the same error outside it."""
    from models.train import depth as M
    rng = np.random.default_rng(1)
    t = torch.from_numpy(rng.uniform(0.1, 1, (1, 1, 16, 16)).astype(np.float32))
    pred = 2.0 * t + 0.3
    pred_in, pred_out = pred.clone(), pred.clone()
    pred_in[..., 4:8, 4:8] += 1.0
    pred_out[..., 10:14, 10:14] += 1.0
    fg = torch.zeros_like(t)
    fg[..., 3:9, 3:9] = 1.0
    w = 1.0 + 5.0 * fg
    plain, _ = M.ssi_loss(pred_in, t)
    uniform, _ = M.ssi_loss(pred_in, t, weight=torch.ones_like(t))
    assert float(uniform) == pytest.approx(float(plain), rel=1e-6)
    inside, _ = M.ssi_loss(pred_in, t, weight=w)
    outside, _ = M.ssi_loss(pred_out, t, weight=w)
    assert float(inside) > 2.0 * float(outside)


def test_foreground_mask_covers_the_scaled_box_and_its_margin() -> None:
    from models.train import depth as M
    img = np.zeros((288, 512, 3), np.uint8)
    d = np.full((288, 512), 50.0, np.float16)
    _, disp, fg = M.prepare_frame(img, d, [(128.0, 144.0, 256.0, 216.0)])
    assert fg.shape == disp.shape == (M.INPUT_H, M.INPUT_W)
    sx, sy = M.INPUT_W / 512, M.INPUT_H / 288
    r0, c0 = int(144 * sy) - M.FG_MARGIN_PX, int(128 * sx) - M.FG_MARGIN_PX
    r1, c1 = int(np.ceil(216 * sy)) + M.FG_MARGIN_PX, int(np.ceil(256 * sx)) + M.FG_MARGIN_PX
    assert fg[r0:r1, c0:c1].all() and fg.sum() == (r1 - r0) * (c1 - c0)
    assert not M.prepare_frame(img, d)[2].any()


def test_nearest_target_keeps_a_thin_boom_at_its_own_depth() -> None:
    """A boom one frame pixel wide at 40 m against the sky: the area mean blends it with the sky
    and puts it farther; the nearest target keeps 1/40 on every input pixel it touches, and an
    unknown footprint stays unknown either way."""
    from models.train import depth as M
    img = np.zeros((288, 512, 3), np.uint8)
    d = np.full((288, 512), np.inf, np.float32)
    d[100:200, 301] = 40.0                    # a vertical boom, one pixel wide
    d[250:288, :] = 80.0                      # ground
    d[260, 10] = np.nan                       # one unknown pixel
    _, area, _ = M.prepare_frame(img, d, target="area")
    _, near, _ = M.prepare_frame(img, d, target="nearest")
    rows = slice(int(np.ceil(100 * M.INPUT_H / 288)), int(200 * M.INPUT_H / 288))
    boom_area = np.nanmax(area[rows].astype(np.float32), axis=1)
    boom_near = np.nanmax(near[rows].astype(np.float32), axis=1)
    assert np.all(boom_area < 0.9 / 40.0)     # the blend reads the boom over 11 % far
    assert np.allclose(boom_near, 1 / 40.0, rtol=1e-3)
    cols = np.flatnonzero(np.isclose(near[rows][0].astype(np.float32), 1 / 40.0, rtol=1e-3))
    assert 1 <= len(cols) <= 2 and abs(cols.mean() - 301 * M.INPUT_W / 512) <= 1.0
    r_unknown, c_unknown = int(260 * M.INPUT_H / 288), int(10 * M.INPUT_W / 512)
    assert np.isnan(area[r_unknown, c_unknown]) and np.isnan(near[r_unknown, c_unknown])
    assert np.allclose(near[-5:].astype(np.float32), 1 / 80.0, rtol=1e-3)   # flat ground unchanged
    with pytest.raises(ValueError, match="target"):
        M.prepare_frame(img, d, target="median")


def test_map_of_perfect_and_empty_detections() -> None:
    from models.train.detector import evaluate_detections
    t = [{"box": np.array([[10, 10, 50, 40]], np.float32), "cls": np.array([0]),
          "height": np.array([10.0], np.float32), "range": np.array([60.0], np.float32)}]
    perfect = [[((10, 10, 50, 40), 0.9, 0, 10.5, 0.0)]]
    r = evaluate_detections(perfect, t)
    assert r["AP50"]["mobile_crane"] == pytest.approx(1.0)
    assert r["height"]["median_abs_m"] == pytest.approx(0.5)
    assert evaluate_detections([[]], t)["AP50"]["mobile_crane"] == 0.0


def test_box_edges_say_where_matched_boxes_sit_against_the_truth() -> None:
    """Four cranes boxed with their bottoms 2 px low and one 3 px high, sides 1 px out; a person
    boxed exactly; a false box that matches nothing counts in none of it."""
    from models.train.detector import evaluate_detections
    truth = np.array([[100, 50, 140, 90], [200, 60, 230, 95], [300, 40, 360, 100], [20, 20, 60, 70],
                      [400, 80, 460, 120]], np.float32)
    t = [{"box": np.vstack([truth, [[500, 100, 504, 112]]]), "cls": np.array([0, 0, 0, 0, 0, 6]),
          "height": np.full(6, 10.0, np.float32), "range": np.full(6, 60.0, np.float32)}]
    shift = [(-1, 0, 1, 2)] * 4 + [(-1, 0, 1, -3)]
    dets = [[(tuple(b + np.array(s)), 0.9, 0, None, None) for b, s in zip(truth, shift)]
            + [((500, 100, 504, 112), 0.8, 6, None, None), ((600, 10, 630, 40), 0.7, 0, None, None)]]
    e = evaluate_detections(dets, t)["box_edges"]
    crane = e["mobile_crane"]
    assert crane["n"] == 5 and crane["bottom_px"]["median"] == pytest.approx(2.0)
    assert crane["bottom_below_1px"] == pytest.approx(0.8) and crane["bottom_above_1px"] == pytest.approx(0.2)
    assert crane["sides_out_px_median"] == pytest.approx(1.0) and crane["top_px_median"] == pytest.approx(0.0)
    assert e["person"]["n"] == 1 and e["person"]["bottom_px"]["median"] == 0.0
    assert e["all"]["n"] == 6


def test_exports_load_in_the_pipeline_runners(tmp_path: Path, frames) -> None:
    from firmware_host.unit.models_loader import load_depth, load_detector
    from models.train import depth as P
    from models.train import detector as M
    torch.manual_seed(0)
    net = M.TwDet().eval()
    M.export(net, tmp_path, "det")
    (tmp_path / "det.json").write_text(json.dumps(M.manifest_dict("det.onnx", 0.01)))
    det = load_detector(tmp_path / "det.json", 1)
    img = frames.images[0]
    out = det.detect(img)
    assert all(d.height_m is not None and d.height_log_sigma is not None for d in out)
    # the ONNX export computes what the torch net does
    from pipeline.onnx_session import preprocess
    x, _ = preprocess(img, det.manifest.input)
    o, h = det.session.run(["output0", "height"], {"images": x})
    with torch.no_grad():
        ro, rh = M.ExportWrapper(net, M.INPUT_H, M.INPUT_W).eval()(torch.from_numpy(x))
    assert o.shape == (1, 4 + len(D.CLASSES), 3024) and h.shape == (1, 2, 3024)
    assert np.allclose(o, ro.numpy(), atol=1e-3) and np.allclose(h, rh.numpy(), atol=1e-3)
    P.export(P.TwDepth().eval(), tmp_path, "dep")
    (tmp_path / "dep.json").write_text(json.dumps(P.manifest_dict("dep.onnx")))
    dep = load_depth(tmp_path / "dep.json", 1)
    v = dep.predict(img).values
    assert v.shape == img.shape[:2] and np.isfinite(v).all() and (v >= 0).all()


@pytest.mark.slow
def test_ppcdo_loss_falls_and_export_loads(tmp_path: Path) -> None:
    from firmware_host.unit.models_loader import load_ppcdo
    from models.train import ppcdo as M
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    exact = rng.normal(size=(4, M.N_POINTS, 3)) * (1.0, 2.0, 0.5)
    pseudo = exact + rng.normal(size=exact.shape) * (0.0, 0.0, 0.6)    # smeared along the ray
    x, y, _ = M.normalise(pseudo, exact)
    x, y = torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.float32))
    net = M.TwPpcdo()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        loss, _ = M.ppcdo_loss(net, x, y)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.95 * losses[0], losses
    M.export(net, tmp_path, "pp")
    (tmp_path / "pp.json").write_text(json.dumps(M.manifest_dict("pp.onnx")))
    runner = load_ppcdo(tmp_path / "pp.json", 1)
    out = runner.refine(pseudo[0])
    assert out.shape == pseudo[0].shape and np.isfinite(out).all()


def test_ppcdo_pairs_are_lifted_as_the_unit_lifts() -> None:
    """The pseudo cloud keeps the mask pixels the unit's lifting would keep (the dominant depth
    mode: a far smear of a few pixels is dropped) and lies in the camera frame."""
    from types import SimpleNamespace
    from models.train import ppcdo as M
    from pipeline.camera import Intrinsics
    h, w = 120, 200
    rows = np.arange(h, dtype=float)[:, None] * np.ones((1, w))
    z = 200.0 + rows                                  # background 200-320 m, rising to the top
    ids = np.zeros((h, w), np.int32)
    ids[40:80, 60:140] = 7
    z[ids == 7] = 100.0
    rel = 1.0 / z
    smear = np.zeros_like(ids, bool)
    smear[40:44, 60:140] = True                       # the network reads the top rows far
    rel[smear] = 1.0 / 900.0
    model = SimpleNamespace(predict=lambda image: SimpleNamespace(values=rel.astype(np.float32)))
    intr = Intrinsics(w, h, 150.0, 150.0, w / 2, h / 2)
    placed = [SimpleNamespace(cls="excavator", ident=7)]
    pairs = M.frame_pairs(None, z.astype(np.float32), ids, placed, intr, model, np.random.default_rng(0))
    assert len(pairs) == 1
    pseudo, exact, cls, rng = pairs[0]
    assert cls == M.CLASSES.index("excavator") and rng == pytest.approx(100.0)
    assert np.allclose(pseudo[:, 2], 100.0, rtol=1e-3), "the far smear is not in the pseudo cloud"
    assert np.allclose(exact[:, 2], 100.0)
    u = pseudo[:, 0] * intr.fx / pseudo[:, 2] + intr.cx - 0.5
    v = pseudo[:, 1] * intr.fy / pseudo[:, 2] + intr.cy - 0.5
    assert u.min() >= 60 - 1e-6 and u.max() <= 139 + 1e-6
    assert v.min() >= 44 - 1e-6 and v.max() <= 79 + 1e-6, "camera frame: y grows down the image"
    every = M.frame_pairs(None, z.astype(np.float32), ids, placed, intr, model, np.random.default_rng(0),
                          mode_filter=False)[0][0]
    assert every[:, 2].max() > 800, "the v0.2 pairs (no mode filter) keep the smear"
    rel[60, 60:100] = np.nan                          # pixels the network gave no value
    holed = M.frame_pairs(None, z.astype(np.float32), ids, placed, intr, model, np.random.default_rng(0))
    assert len(holed) == 1 and np.allclose(holed[0][0][:, 2], 100.0, rtol=1e-3)


def test_zoom_crop_boxes_follow_the_pixels() -> None:
    from models.train.detector import zoom_crop
    img = np.zeros((288, 512, 3), np.uint8)
    img[100:140, 200:260] = 255                      # the object: x 200..260, y 100..140
    img[10:14, 500:512] = 255                        # a sliver at the right border
    t = {"box": np.array([[200, 100, 260, 140], [500, 10, 512, 14]], np.float32),
         "cls": np.array([1, 2]), "height": np.array([4.0, 1.0], np.float32),
         "range": np.array([80.0, 90.0], np.float32), "trunc": np.array([False, True])}
    rng = np.random.default_rng(0)
    kept = 0
    for _ in range(30):
        out, tt = zoom_crop(img, {k: v.copy() for k, v in t.items()}, rng)
        assert out.shape == img.shape
        assert all(len(v) == len(tt["box"]) for v in tt.values())
        for b, c in zip(tt["box"], tt["cls"]):
            if c != 1:
                continue
            kept += 1
            ys, xs = np.nonzero(out[..., 0] > 127)
            sel = (xs >= b[0] - 3) & (xs < b[2] + 3) & (ys >= b[1] - 3) & (ys < b[3] + 3)
            x1, y1, x2, y2 = xs[sel].min(), ys[sel].min(), xs[sel].max() + 1, ys[sel].max() + 1
            assert np.allclose([x1, y1, x2, y2], b, atol=2.5), (b, (x1, y1, x2, y2))
    assert kept >= 10                                  # the object survives most crops


def test_zoom_out_and_appearance_keep_boxes_on_the_object() -> None:
    from models.train.detector import appearance, zoom_out
    img = np.full((288, 512, 3), 40, np.uint8)
    img[100:140, 200:260] = 255
    t = {"box": np.array([[200, 100, 260, 140]], np.float32), "cls": np.array([1]),
         "height": np.array([4.0], np.float32), "range": np.array([80.0], np.float32),
         "trunc": np.array([False])}
    rng = np.random.default_rng(1)
    for _ in range(20):
        out, tt = zoom_out(img, {k: v.copy() for k, v in t.items()}, rng)
        out = appearance(out, rng)
        assert out.shape == img.shape and out.dtype == np.uint8
        (b,) = tt["box"]
        ys, xs = np.nonzero(out.max(axis=2) > 150)
        assert np.allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], b, atol=2.5)


def test_sigma_scale_shifts_only_the_exported_log_sigma() -> None:
    from models.train import detector as M
    torch.manual_seed(0)
    net = M.TwDet().eval()
    x = torch.rand(1, 3, M.INPUT_H, M.INPUT_W)
    with torch.no_grad():
        o1, h1 = M.ExportWrapper(net, M.INPUT_H, M.INPUT_W).eval()(x)
        o2, h2 = M.ExportWrapper(net, M.INPUT_H, M.INPUT_W, sigma_scale=2.0).eval()(x)
    assert torch.allclose(o1, o2) and torch.allclose(h1[:, 0], h2[:, 0])
    assert torch.allclose(h2[:, 1] - h1[:, 1], torch.full_like(h1[:, 1], math.log(2.0)), atol=1e-6)


def test_laplace_sigma_scale_from_matched_errors() -> None:
    from models.train.detector import LAPLACE_1SIGMA, evaluate_detections
    rng = np.random.default_rng(0)
    n = 400
    boxes = np.column_stack([np.arange(n) * 0.0 + 10, np.full(n, 10.0), np.full(n, 50.0),
                             np.full(n, 40.0)]).astype(np.float32)
    # per frame one object; the head says sigma = 0.5 m but the errors are Laplace with std 1 m
    err = rng.laplace(0, 1 / math.sqrt(2), n)
    targets = [{"box": boxes[i:i + 1], "cls": np.array([0]), "height": np.array([10.0], np.float32),
                "range": np.array([60.0], np.float32)} for i in range(n)]
    dets = [[((10, 10, 50, 40), 0.9, 0, 10.0 + err[i], math.log(0.5))] for i in range(n)]
    h = evaluate_detections(dets, targets)["height"]
    assert h["coverage_1sigma"] < 0.6                       # over-confident as given
    assert h["sigma_scale_for_laplace"] == pytest.approx(2.0, rel=0.15)
    assert 0.75 < LAPLACE_1SIGMA < 0.76


def test_device_job_renders_then_trains_and_leaves_a_checkpoint_that_resumes(tmp_path: Path) -> None:
    """The prepared GPU job, run here on the CPU at toy size: it renders the held-out split and the
    recipe's scenes, fine-tunes from the shipped checkpoint and writes what came of it."""
    from models.train import device_job
    from models.train.common import load_checkpoint
    out, data = tmp_path / "out", tmp_path / "data"
    assert device_job.main(["--recipe", "depth_gpu", "--out", str(out), "--data", str(data),
                            "--minutes", "3", "--workers", "2", "--device", "cpu", "--threads", "1",
                            "--steps", "2", "--batch", "2", "--scenes", "1:0-2",
                            "--heldout-scenes", "1"]) == 0
    summary = json.loads((out / "device_job.json").read_text())
    assert summary["scenes_made"] == 3 and summary["chunks_skipped"] == 0
    assert summary["steps_reached"] == 2 and summary["train_frames"] == 8
    st = load_checkpoint(out / "depth_gpu.pt")
    assert st["config"]["init_from"]["checkpoint"].endswith("depth_fg.pt")
    assert st["config"]["fg_weight"] == 5.0 and st["config"]["target"] == "area"
    assert sorted(p.name for p in (data / "train").glob("*.npz")) == ["scene_s1_00000.npz",
                                                                     "scene_s1_00001.npz"]


def test_device_job_skips_what_the_render_deadline_leaves_and_names_a_missing_gpu(tmp_path: Path) -> None:
    import time

    from models.train import device_job
    from models.train.common import train_device
    res = device_job.render(tmp_path, "1:0-16", workers=1, deadline=time.monotonic(),
                            heldout_scenes=2, log=lambda *_: None)
    assert res == {"scenes_made": 0, "chunks_skipped": 3}    # one held-out chunk, two train chunks
    assert not list(tmp_path.rglob("*.npz"))
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(SystemExit, match="--device cuda"):
        train_device("cuda")
    with pytest.raises(SystemExit, match="--device 'gpu'"):
        train_device("gpu")


def test_frames_read_on_threads_come_in_order_with_a_bounded_read_ahead() -> None:
    taken = []

    def items():
        for i in range(100):
            taken.append(i)
            yield i

    out = []
    for y in D.ordered_map(lambda x: x * 3, items(), workers=4, window=8):
        assert len(taken) - len(out) <= 9          # the window plus the one refilled
        out.append(y)
    assert out == [3 * i for i in range(100)]
    assert list(D.ordered_map(lambda x: x, iter(()), workers=4)) == []
