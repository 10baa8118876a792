"""The PyTorch reference model (``shapenetcoco.model``, extra ``[model]``): data loading,
networks, losses, DLT, and train / eval / predict end to end on a tiny generated dataset."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from conftest import ROOT, run_cli
from shapenetcoco.geometry import chamfer as ch
from shapenetcoco.dataset import points
from shapenetcoco.cli import main
from shapenetcoco.geometry import dlt
from shapenetcoco.model import losses, nets
from shapenetcoco.model.data import (
    MASK_00,
    MASK_01,
    NOCS_00,
    NOCS_01,
    PEEL,
    MultiViewDataset,
    ViewCountBatchSampler,
    ViewDataset,
    list_instances,
    load_view,
    read_camera,
)
from shapenetcoco.model.train import TrainConfig, make_loader, run_epoch, train

SMALL = ["--size", "32x24", "--width-mult", "0.125", "--no-progress"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """6 procedural cars, 5 views at 64x48 (5 train, 1 test instances with seed 0)."""
    out = tmp_path_factory.mktemp("model") / "tiny"
    run_cli("generate", out, "--categories", "cars", "--limit", 6, "--variant", "plain", "--views", 5,
            "--width", 64, "--height", 48, "--samples", 2, "--no-progress", check=0)
    assert list_instances(out, "train", "cars") and list_instances(out, "test", "cars")
    return out


def invoke(*args):
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result


# --- networks ----------------------------------------------------------------------------

@pytest.mark.parametrize("train_mode", [False, True])
def test_permutation_equivariance(train_mode):
    torch.manual_seed(0)
    net = nets.MultiViewSegNet(width=0.125).train(train_mode)
    net.net.decoder[-1][-1].reset_parameters()      # full-size outputs (the init scales them down)
    x = torch.rand(2, 5, 3, 24, 32)
    perm = torch.tensor([3, 0, 4, 2, 1])
    with torch.no_grad():
        a = net(x)[:, perm]
        b = net(x[:, perm])
    assert a.shape == (2, 5, 11, 24, 32)
    assert torch.allclose(a, b, atol=1e-5), float((a - b).abs().max())
    if not train_mode:
        return
    # and the views exchange information: changing one view changes the others' outputs
    # (with batch statistics; untrained eval-mode BN shrinks the deep features)
    y = x.clone()
    y[:, 0] = torch.rand(2, 3, 24, 32)
    with torch.no_grad():
        assert (net(y)[:, 1:] - net(x)[:, 1:]).abs().max() > 1e-3


def test_set_norm_is_batchnorm_of_one_set():
    """The multi-view net normalises each set by its own statistics: equal to BatchNorm in
    training mode with one set per batch, and independent of the other sets in a batch."""
    torch.manual_seed(0)
    bn = nets.MultiViewSegNet(width=0.125, set_norm=False).train()
    sn = nets.MultiViewSegNet(width=0.125).eval()
    sn.load_state_dict(bn.state_dict())
    x = torch.rand(1, 5, 3, 24, 32)
    with torch.no_grad():
        assert torch.allclose(bn(x), sn(x), atol=1e-5)
        sets = torch.rand(3, 4, 3, 24, 32)
        alone = torch.cat([sn(sets[i:i + 1]) for i in range(3)])
        assert torch.allclose(sn(sets), alone, atol=1e-6)


def test_any_number_of_views():
    torch.manual_seed(0)
    net = nets.MultiViewSegNet(width=0.125).eval()
    with torch.no_grad():
        for v in range(1, 8):
            out = net(torch.rand(1, v, 3, 24, 32))
            assert out.shape == (1, v, 11, 24, 32) and torch.isfinite(out).all()
    single = nets.SegNet(width=0.125).eval()
    with torch.no_grad():
        for h, w in ((24, 32), (48, 64), (72, 96), (30, 41)):
            assert single(torch.rand(2, 3, h, w)).shape == (2, 11, h, w)


@pytest.mark.parametrize("pe,pe_at", [("scaled", "all"), ("subtract", "bottleneck"), ("subtract", "decoder")])
def test_multiview_variants_equivariant(pe, pe_at):
    torch.manual_seed(0)
    net = nets.MultiViewSegNet(width=0.125, pe=pe, pe_at=pe_at, alpha_init=0.5).train()
    net.net.decoder[-1][-1].reset_parameters()
    x = torch.rand(1, 4, 3, 24, 32)
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        assert torch.allclose(net(x)[:, perm], net(x[:, perm]), atol=1e-5)
        y = x.clone()
        y[:, 0] = torch.rand(1, 3, 24, 32)
        assert (net(y)[:, 1:] - net(x)[:, 1:]).abs().max() > 1e-4      # the views exchange information
    assert nets.pe_sites("all") == list(range(9)) and nets.pe_sites("bottleneck") == [4, 5]


def test_multiview_without_exchange_is_the_single_view_net():
    """alpha = 0 (or pe = none) with BatchNorm's running averages: exactly SegNet on each view."""
    torch.manual_seed(0)
    single = nets.SegNet(width=0.125).eval()
    for kw in (dict(pe="scaled", alpha_init=0.0), dict(pe="none")):
        multi = nets.MultiViewSegNet(width=0.125, set_norm=False, **kw).eval()
        multi.net.load_state_dict(single.state_dict())
        x = torch.rand(2, 3, 3, 24, 32)
        with torch.no_grad():
            assert torch.allclose(multi(x), single(x.reshape(6, 3, 24, 32)).reshape(2, 3, 11, 24, 32),
                                  atol=1e-5)


def test_segnet_full_width_layout():
    net = nets.SegNet(width=1.0)
    convs = [m for m in net.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [64] * 2 + [128] * 2 + [256] * 3 + [512] * 3 + [512] * 3
    dec = [m for m in net.decoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert dec[0].in_channels == 1024 and dec[-1].out_channels == 11     # skip concatenation, 11 outputs


# --- losses ------------------------------------------------------------------------------

def _target(n=2, h=24, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(n, 11, h, w, generator=g)
    mask = (torch.rand(n, 1, h, w, generator=g) > 0.5).float()
    t[:, MASK_00], t[:, MASK_01] = mask[:, 0], mask[:, 0]
    for sl in (NOCS_00, NOCS_01, PEEL):
        t[:, sl] *= mask
    return t


def _perfect(target):
    p = target.clone()
    p[:, MASK_00] = torch.where(target[:, MASK_00] > 0.5, 40.0, -40.0)   # logits
    p[:, MASK_01] = torch.where(target[:, MASK_01] > 0.5, 40.0, -40.0)
    return p


def test_loss_zero_for_perfect_prediction():
    t = _target()
    total, parts = losses.mask_l2_loss(_perfect(t), t)
    assert float(total) < 1e-12 and all(v < 1e-12 for v in parts.values())
    assert float(losses.l2_loss(_perfect(t), t)[0]) == 0.0
    # (B, V, ...) multi-view layout
    assert float(losses.mask_l2_loss(_perfect(t)[None], t[None])[0]) < 1e-12


def test_loss_ignores_pixels_outside_the_mask():
    t = _target()
    p = _perfect(t)
    outside = (t[:, MASK_00:MASK_00 + 1] < 0.5).expand(-1, 3, -1, -1)
    q = p.clone()
    for sl in (NOCS_00, NOCS_01, PEEL):
        q[:, sl] = torch.where(outside, torch.full_like(q[:, sl], 7.0), q[:, sl])
    assert float(losses.mask_l2_loss(q, t)[0]) == float(losses.mask_l2_loss(p, t)[0])
    assert float(losses.l2_loss(q, t)[0]) > 1.0                  # the plain L2 does count them
    # inside the mask: 0.3 * mean per-pixel norm per layer; (0.3, 0.4, 0) has norm 0.5
    r = p.clone()
    inside = 1.0 - outside[:, :1].float()
    r[:, 0] += 0.3 * inside[:, 0]
    r[:, 1] += 0.4 * inside[:, 0]
    total, parts = losses.mask_l2_loss(r, t)
    assert parts["l2_00"] == pytest.approx(0.5, abs=1e-6) and parts["l2_01"] < 1e-12
    assert float(total) == pytest.approx(0.3 * 0.5, abs=1e-6)
    # masks: 0.7 * BCE over every pixel
    s = p.clone()
    s[:, MASK_00] = 0.0                                           # p = 0.5 everywhere
    assert float(losses.mask_l2_loss(s, t)[0]) == pytest.approx(0.7 * np.log(2), abs=1e-6)


def test_loss_without_the_peel_ignores_its_channels():
    """--no-peel (Table 1's NOCS+Mask row): the peeled colour's channels change neither loss nor
    get a gradient; the other terms are those of the full loss."""
    t = _target()
    p = _perfect(t)
    p[:, NOCS_00] += 0.1
    q = p.clone()
    q[:, PEEL] += 5.0
    for name in losses.LOSSES:
        full, no_peel = losses.get(name), losses.get(name, peel=False)
        assert float(full(q, t)[0]) > float(full(p, t)[0]) + 1.0          # the full loss counts them
        assert float(no_peel(q, t)[0]) == float(no_peel(p, t)[0])
        total, parts = no_peel(p, t)
        assert "l2_peel" not in parts
        assert float(total) == pytest.approx(float(full(p, t)[0]) - full(p, t)[1]["l2_peel"] *
                                             (losses.W_L2 if name == "mask-l2" else 1.0), abs=1e-6)
        r = q.clone().requires_grad_(True)
        no_peel(r, t)[0].backward()
        assert float(r.grad[:, PEEL].abs().max()) == 0.0 and float(r.grad[:, NOCS_00].abs().max()) > 0.0
    assert TrainConfig(data="d", out="o").peel is True


def test_loss_gradient_finite_at_zero_error():
    t = _target()
    p = _perfect(t).requires_grad_(True)
    losses.mask_l2_loss(p, t)[0].backward()
    assert torch.isfinite(p.grad).all()


# --- data --------------------------------------------------------------------------------

def test_view_dataset_layout(tiny):
    ds = ViewDataset(tiny, "train", "cars")
    assert len(ds) == 5 * len(ds.instances)
    item = ds[0]
    assert item["rgb"].shape == (3, 48, 64) and item["target"].shape == (11, 48, 64)
    t = item["target"].numpy()
    assert set(np.unique(t[MASK_00])) == {0.0, 1.0}
    assert (t[NOCS_00][:, t[MASK_00] == 0] == 0).all() and (t[PEEL][:, t[MASK_01] == 0] == 0).all()
    assert item["K"].shape == (3, 3) and item["world_to_camera"].shape == (4, 4)
    assert item["synset"] == "02958343" and isinstance(item["view"], int)
    # 8-bit PNGs give the same targets up to quantisation
    png = ViewDataset(tiny, "train", "cars", source="png")[0]["target"].numpy()
    assert (png[MASK_00] == t[MASK_00]).mean() > 0.999
    both = (png[MASK_00] > 0) & (t[MASK_00] > 0)
    assert np.abs(png[NOCS_00][:, both] - t[NOCS_00][:, both]).max() <= 0.5 / 255 + 1e-5
    assert np.abs(png[PEEL][:, both] - t[PEEL][:, both]).max() <= 0.5 / 255 + 1e-3
    # nearest-neighbour resize keeps masks binary and scales K
    small = ViewDataset(tiny, "train", "cars", size=(32, 24))[0]
    assert small["target"].shape == (11, 24, 32)
    assert set(np.unique(small["target"][MASK_00].numpy())) <= {0.0, 1.0}
    assert np.allclose(small["K"][0, 0], item["K"][0, 0] / 2)
    assert np.allclose(small["K"][0, 2], (item["K"][0, 2] + 0.5) / 2 - 0.5)


def test_multiview_dataset_fixed_and_variable(tiny):
    fixed = MultiViewDataset(tiny, "train", "cars", size=(32, 24), views=3, seed=1)
    item = fixed[0]
    assert item["rgb"].shape == (3, 3, 24, 32) and item["target"].shape == (3, 11, 24, 32)
    assert len(set(item["view"].tolist())) == 3
    assert fixed[0]["view"].tolist() == item["view"].tolist()      # seeded
    orders = set()
    for epoch in range(4):
        fixed.set_epoch(epoch)
        orders.add(tuple(fixed[0]["view"].tolist()))
    assert len(orders) > 1                                         # random subsets / orders per epoch
    ordered = MultiViewDataset(tiny, "train", "cars", size=(32, 24), views=5, shuffle_views=False)
    assert ordered[0]["view"].tolist() == [0, 1, 2, 3, 4]
    var = MultiViewDataset(tiny, "train", "cars", size=(32, 24), views=5, variable=True)
    sampler = ViewCountBatchSampler(var, batch_size=2, seed=0)
    seen = set()
    for epoch in range(6):
        var.set_epoch(epoch)
        for batch in sampler:
            n = {k[1] for k in batch}
            assert len(n) == 1 and 1 <= n.pop() <= 5
            seen |= {k[1] for k in batch}
            assert var[batch[0]]["rgb"].shape[0] == batch[0][1]
    assert len(seen) > 2


# --- DLT ---------------------------------------------------------------------------------

def test_dlt_synthetic_exact():
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0.5, 320], [0, 480, 240], [0, 0, 1]])
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    t = np.array([0.1, -0.2, 3.0])
    X = rng.uniform(-0.5, 0.5, size=(50, 3))
    x = dlt.project(K @ np.c_[R, t], X)
    Ke, Re, te, C = dlt.decompose(dlt.dlt(x, X))
    assert np.allclose(Ke, K, atol=1e-6) and np.allclose(Re, R, atol=1e-9) and np.allclose(te, t, atol=1e-8)
    assert np.allclose(C, -R.T @ t, atol=1e-8)


def test_dlt_recovers_true_camera_from_ground_truth_maps(tiny):
    inst = list_instances(tiny, "train", "cars")[0]
    for v in inst.indices:
        d = load_view(inst.folder, v)
        cam = read_camera(inst.folder, v)
        est = dlt.camera_from_map(d["target"][NOCS_00], d["target"][MASK_00] > 0.5, K=cam["K"])
        _, R, C = dlt.true_nocs_camera(cam["K"], cam["world_to_camera"], cam["nocs"]["centre"],
                                       cam["nocs"]["diagonal"])
        assert est["rms_px"] < 1e-3 and est["front"] == 1.0
        assert np.abs(est["K"] - np.asarray(cam["K"])).max() < 0.01          # px
        assert dlt.rotation_error_deg(est["R"], R) < 0.01
        assert np.linalg.norm(est["C"] - C) < 1e-4                          # bounding-box diagonals
        assert np.linalg.norm(est["C_known_K"] - C) < 1e-4 and dlt.rotation_error_deg(est["R_known_K"], R) < 0.01
        # the same through the robust path, and from the layer-01 (X-NOCS) map
        rob = dlt.camera_from_map(d["target"][NOCS_00], d["target"][MASK_00] > 0.5, robust=True)
        assert np.linalg.norm(rob["C"] - C) < 1e-4
        back = dlt.camera_from_map(d["target"][NOCS_01], d["target"][MASK_01] > 0.5)
        assert np.linalg.norm(back["C"] - C) < 1e-3


def test_dlt_twin_behind_near_planar_points():
    """Near-planar points: the twin camera on the other side projects them alike with every
    point behind it; ``refine`` started from the twin returns the camera in front."""
    rng = np.random.default_rng(1)
    K = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
    X = np.c_[rng.uniform(0.2, 0.8, (300, 2)), 0.5 + rng.normal(0, 0.003, 300)]
    c, s_ = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
    t = -R @ np.array([0.5, 0.5, 0.5]) + np.array([0, 0, 2.0])
    x = dlt.project(K @ np.c_[R, t], X) + rng.normal(0, 0.3, (300, 2))
    Rm, tm = dlt.mirror_pose(R, t, X)
    assert np.linalg.det(Rm) == pytest.approx(1.0) and (dlt.depths(K, Rm, tm, X) < 0).all()
    assert dlt.reprojection_rms(K @ np.c_[Rm, tm], x, X) < 2.0
    _, Rr, tr = dlt.refine(x, X, K, Rm, tm, free_K=False)
    assert (dlt.depths(K, Rr, tr, X) > 0).all() and dlt.rotation_error_deg(Rr, R) < 3.0


# --- training ----------------------------------------------------------------------------

def test_overfits_tiny_dataset(tiny, tmp_path):
    """One instance's 5 views, one batch: the loss falls by more than 10x."""
    cfg = TrainConfig(data=str(tiny), out=str(tmp_path / "run"), category="cars", width_px=32, height_px=24,
                      epochs=300, batch_size=5, lr=3e-3, width=0.25, limit=1, progress=False,
                      save_every=100)
    torch.manual_seed(cfg.seed)
    loader = make_loader(cfg, "train", shuffle=False, instances=list_instances(tiny, "train", "cars")[:1])
    loss_fn = losses.get("mask-l2")
    before = run_epoch(nets.build("single", cfg.width), loader, loss_fn)["loss"]
    ckpt = train(cfg, echo=lambda *_: None)
    model = nets.build("single", cfg.width)
    model.load_state_dict(ckpt["model"])
    after = run_epoch(model, loader, loss_fn)["loss"]
    print(f"overfit: loss {before:.4f} -> {after:.4f} ({before / after:.1f}x)")
    assert before / after > 10
    assert len(ckpt["history"]) == 300 and (tmp_path / "run" / "log.jsonl").read_text().count("\n") == 300


def test_resume_equals_uninterrupted(tiny, tmp_path):
    base = ["model", "train", tiny, "--category", "cars", "--mode", "multi", "--views", "3", "--variable",
            "--batch-size", "2", *SMALL]
    assert invoke(*base, "--out", tmp_path / "a", "--epochs", 2).exit_code == 0
    r1 = invoke(*base, "--out", tmp_path / "b", "--epochs", 1)
    r2 = invoke(*base, "--out", tmp_path / "b", "--epochs", 2)
    assert r1.exit_code == 0 and r2.exit_code == 0 and "resuming" in r2.output
    log_a = [json.loads(s) for s in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    log_b = [json.loads(s) for s in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in log_b] == [1, 2]
    for ea, eb in zip(log_a, log_b):
        assert ea["train"]["loss"] == pytest.approx(eb["train"]["loss"], rel=1e-5)
    # other settings on the same run folder are refused
    r3 = invoke(*base[:-5], "--size", "64x48", "--width-mult", "0.125", "--no-progress",
                "--out", tmp_path / "b", "--epochs", 3)
    assert r3.exit_code == 2 and "other settings" in r3.output


def test_pool_views_init_and_old_configs(tiny, tmp_path):
    """pool_views limits the training views; init copies a single-view run into a multi-view
    one; checkpoints without the multi-view options load with their defaults."""
    from dataclasses import asdict

    from shapenetcoco.model.train import build_model, init_from_single, model_from_checkpoint, training_instances

    base = dict(data=str(tiny), category="cars", width_px=32, height_px=24, width=0.125, epochs=1,
                progress=False)
    insts = training_instances(TrainConfig(out="x", pool_views=2, **base))
    assert insts and all(inst.indices == (0, 1) for inst in insts)
    assert all(len(inst.indices) == 5 for inst in training_instances(TrainConfig(out="x", **base)))
    single = train(TrainConfig(out=str(tmp_path / "s"), pool_views=2, **base), echo=lambda *_: None)
    multi_cfg = TrainConfig(out=str(tmp_path / "m"), mode="multi", views=2, pool_views=2, pe="scaled",
                            alpha_init=0.0, init=str(tmp_path / "s"), **base)
    m = build_model(asdict(multi_cfg))
    init_from_single(m, tmp_path / "s")
    assert torch.equal(m.net.encoder[0][0][0].weight, single["model"]["encoder.0.0.0.weight"])
    ckpt = train(multi_cfg, echo=lambda *_: None)
    assert ckpt["config"]["pe"] == "scaled" and len(ckpt["history"]) == 1
    old = {**ckpt, "config": {k: v for k, v in ckpt["config"].items()
                              if k not in ("pe", "pe_at", "alpha_init", "set_norm", "pool_views", "init")}}
    old["model"] = nets.MultiViewSegNet(width=0.125).state_dict()
    assert isinstance(model_from_checkpoint(old), nets.MultiViewSegNet)
    with pytest.raises(ValueError):
        TrainConfig(out="x", mode="multi", views=5, pool_views=2, **base).check()


def test_train_eval_predict_cli(tiny, tmp_path):
    single, multi = tmp_path / "single", tmp_path / "multi"
    r = invoke("model", "train", tiny, "--out", single, "--category", "cars", "--epochs", 2, *SMALL)
    assert r.exit_code == 0, r.output
    assert "epoch 2/2: train loss" in r.output and (single / "last.pt").is_file()
    r = invoke("model", "train", tiny, "--out", multi, "--category", "cars", "--mode", "multi", "--views", 5,
               "--epochs", 1, "--loss", "mask-l2", "--source", "png", *SMALL)
    assert r.exit_code == 0, r.output
    r = invoke("model", "eval", tiny, single, multi, "--json", tmp_path / "eval.json", "--no-progress",
               "--threshold", "0.5")
    assert r.exit_code == 0, r.output
    assert "single-view network + union" in r.output and "multi-view network (5 views)" in r.output
    assert "ground truth, k views" in r.output and "Camera by DLT" in r.output
    res = json.loads((tmp_path / "eval.json").read_text())
    assert res["counts"] == [1, 2, 3, 5] and res["instances"] == 1
    assert [m["mode"] for m in res["models"]] == ["single", "multi"]
    gt = res["ground_truth"]["chamfer_x100"]
    assert gt["5"] == 0.0 and gt["1"] > gt["2"] > 0                   # more views, more of the shape
    assert set(res["models"][0]["chamfer_x100"]) == {"1", "2", "3", "5"}
    # predict on a folder of RGB images of one object
    images = tmp_path / "images"
    images.mkdir()
    inst = list_instances(tiny, "test", "cars")[0]
    for v in inst.indices[:3]:
        shutil.copy(inst.folder / f"frame_{v:08d}_Color_00.png", images / f"view{v}.png")
    for ckpt in (single, multi / "last.pt"):
        out = tmp_path / f"pred_{Path(ckpt).stem}"
        r = invoke("model", "predict", ckpt, images, out, "--threshold", "0.5")
        assert r.exit_code == 0, r.output
        assert sorted(p.name for p in out.glob("view0_*")) == [
            "view0_Color_01.png", "view0_NOXRayTL_00.png", "view0_NOXRayTL_01.png", "view0_maps.npz"]
        maps = np.load(out / "view0_maps.npz")
        assert maps["nocs_00"].shape == (3, 24, 32) and maps["mask_01"].shape == (24, 32)
        cams = json.loads((out / "cameras.json").read_text())["cameras"]
        assert [c["image"] for c in cams] == ["view0.png", "view1.png", "view2.png"]
        assert r.output.startswith("3 images, ") and (out / "union.ply").is_file()
        if int(r.output.split(", ")[1].split()[0]) > 0:              # an untrained net may find none
            pts = points.points_from(out / "union.ply")
            assert pts.shape[1] == 3 and ((pts >= 0) & (pts <= 1)).all()


def test_train_cli_ablation_options(tiny, tmp_path):
    """--first-views, --init-from, --pe, --pe-at and --running-bn reach the run's config; a
    multi-view run started from a single-view one begins with its weights; misuse is one line."""
    from shapenetcoco.model.train import load_checkpoint

    single, multi = tmp_path / "single", tmp_path / "multi"
    r = invoke("model", "train", tiny, "--out", single, "--category", "cars", "--epochs", 1, "--first-views", 2,
               *SMALL)
    assert r.exit_code == 0, r.output
    # a learning rate of 1e-30 leaves the weights where --init-from put them
    r = invoke("model", "train", tiny, "--out", multi, "--category", "cars", "--mode", "multi", "--views", 2,
               "--first-views", 2, "--init-from", single, "--pe", "scaled", "--pe-at", "encoder", "--running-bn",
               "--epochs", 1, "--lr", "1e-30", *SMALL)
    assert r.exit_code == 0, r.output
    ckpt, start = load_checkpoint(multi), load_checkpoint(single)
    cfg = ckpt["config"]
    assert (cfg["pool_views"], cfg["init"], cfg["pe"], cfg["pe_at"], cfg["set_norm"]) == (
        2, str(single), "scaled", "encoder", False)
    name = "encoder.0.0.0.weight"
    assert torch.allclose(ckpt["model"]["net." + name], start["model"][name], rtol=0, atol=1e-20)
    # resumed after the single-view run is gone: the run has its own weights
    shutil.move(single, tmp_path / "single_moved")
    r = invoke("model", "train", tiny, "--out", multi, "--category", "cars", "--mode", "multi", "--views", 2,
               "--first-views", 2, "--init-from", single, "--pe", "scaled", "--pe-at", "encoder", "--running-bn",
               "--epochs", 2, "--lr", "1e-30", *SMALL)
    assert r.exit_code == 0 and "epoch 2/2" in r.output, r.output
    bad = [
        (["--mode", "multi", "--views", 2, "--init-from", tmp_path / "none"], "--init-from: " + str(tmp_path / "none")
         + ": no checkpoint there"),
        (["--init-from", single], "--init-from: only for a multi-view run"),
        (["--mode", "multi", "--views", 2, "--init-from", multi], f"--init-from: {multi} is not a single-view run"),
        (["--mode", "multi", "--views", 3, "--first-views", 2], "--first-views: at least --views"),
        (["--first-views", 0], "--first-views: must be >= 1"),
        (["--pe", "none"], "--pe: only for a multi-view run"),
        (["--running-bn"], "--running-bn: only for a multi-view run"),
        (["--mode", "multi", "--views", 2, "--init-from", tmp_path / "junk.pt"], "cannot be read as a checkpoint"),
    ]
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for args, needle in bad:
        r = invoke("model", "train", tiny, "--out", tmp_path / "x", "--category", "cars", *args, *SMALL)
        assert r.exit_code == 2 and needle in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_bad_arguments_exit_2(tiny, tmp_path):
    r = invoke("model", "train", tmp_path / "nowhere", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "DATA" in r.output
    r = invoke("model", "train", tiny, "--out", tmp_path / "x", "--category", "boats")
    assert r.exit_code == 2 and "--category" in r.output
    r = invoke("model", "train", tiny, "--out", tmp_path / "x", "--size", "16x12")
    assert r.exit_code == 2 and "32x24" in r.output
    r = invoke("model", "eval", tiny, tmp_path / "missing")
    assert r.exit_code == 2 and "CHECKPOINT" in r.output


@pytest.mark.blender
def test_train_takes_the_category_a_mesh_dataset_was_made_with(tmp_path):
    """A category outside manifests/categories.json (``--meshes --category "Coffee Mugs"``, folder
    id the slug coffee_mugs) is found by its name, in any case, or by its folder id."""
    import trimesh

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i in range(4):
        trimesh.creation.cylinder(radius=0.3 + 0.05 * i, height=0.8, sections=16).export(str(meshes / f"m{i}.ply"))
    data = tmp_path / "data"
    run_cli("generate", data, "--meshes", meshes, "--category", "Coffee Mugs", "--variant", "plain",
            "--views", 2, "--width", 64, "--height", 48, "--samples", 2, "--no-progress", "--split", "1,0,0")
    assert json.loads((data / "dataset.json").read_text())["categories"]["Coffee Mugs"]["synset"] == "coffee_mugs"
    for given in ("Coffee Mugs", "coffee mugs", "coffee_mugs"):
        assert [i.synset for i in list_instances(data, "train", given)] == ["coffee_mugs"] * 4
    r = invoke("model", "train", data, "--out", tmp_path / "run", "--category", "coffee mugs", "--epochs", 1,
               *SMALL)
    assert r.exit_code == 0, r.output
    assert "epoch 1/1: train loss" in r.output and (tmp_path / "run" / "last.pt").is_file()
    r = invoke("model", "train", data, "--out", tmp_path / "x", "--category", "boats")
    assert r.exit_code == 2 and "unknown category 'boats'" in r.output
    assert "this dataset's own categories: Coffee Mugs" in r.output
    # evaluated on data without that category: one line naming it
    other = tmp_path / "other"
    (other / "splits").mkdir(parents=True)
    (other / "splits" / "test.txt").write_text("02958343/x\n")
    r = invoke("model", "eval", other, tmp_path / "run", "--no-progress")
    assert r.exit_code == 2 and "the checkpoint's category 'coffee mugs' is not one of" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_without_torch_one_line_and_exit_2(tmp_path):
    code = ("import sys; sys.modules['torch'] = None\n"
            "from shapenetcoco.cli import run\n"
            f"sys.argv = ['shapenetcoco', 'model', 'train', {str(tmp_path)!r}, '--out', {str(tmp_path / 'r')!r}]\n"
            "run()\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install -e '.[model]'" in lines[0], proc.stderr
