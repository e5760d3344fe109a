"""`duet analyze latents|patches` end to end: tiny EfficientNet encoder (64 px), a tiny DUET world model
saved through the training checkpoint code, clip .npz files and a LeRobot episode read by the data module."""

import json

import numpy as np
import pytest
import torch

from duetwm.cli import main

T = 6


def _frames(shift_at: int, seed: int, h=48, w=64) -> np.ndarray:
    """A textured scene; from frame ``shift_at`` on a bright square appears (a known change), else static."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    frames = np.repeat(base[None], T, axis=0)
    frames[shift_at:, 10:30, 20:44] = 255
    return frames


def _write_clip(path, shift_at, seed):
    from duetwm.geometry import actions_from_states

    states = np.zeros((T, 7))
    states[:, 0] = 0.4 + 0.01 * np.arange(T)
    states[:, 3] = np.pi
    np.savez(
        path,
        side=_frames(shift_at, seed),
        wrist=_frames(shift_at, seed + 1),
        states=states,
        actions=actions_from_states(states),
    )
    return str(path)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """Two clips with a change at a known frame and a tiny DUET checkpoint on EfficientNet-Lite0 at 64 px."""
    from duetwm.config import Config
    from duetwm.encoders.build import build_encoder
    from duetwm.encoders.config import EncoderConfig
    from duetwm.models.config import ModelConfig
    from duetwm.models.world_model import build_world_model
    from duetwm.train.checkpoint import save_checkpoint, trainable_state_dict

    d = tmp_path_factory.mktemp("analysis")
    clips = [_write_clip(d / "a.npz", 3, 0), _write_clip(d / "b.npz", 2, 10)]
    torch.manual_seed(0)
    cfg = Config(
        name="tiny",
        encoder=EncoderConfig(name="efficientnet-lite0", image_size=64),
        model=ModelConfig(variant="duet", depth=1, width=32, heads=2, xattn_depth=1, xattn_heads=2, max_frames=8),
    )
    enc = build_encoder(cfg.encoder)
    model = build_world_model(cfg.model, enc_dim=enc.dim, patch_grid=enc.patch_grid, encoder=enc)
    run = d / "run"
    save_checkpoint(
        run,
        1,
        model_state=trainable_state_dict(model),
        state={"step": 1},
        config_yaml=cfg.to_yaml(),
        meta={
            "encoder_fingerprint": enc.fingerprint(),
            "enc_dim": enc.dim,
            "patch_grid": list(enc.patch_grid),
            "image_size": enc.image_size,
        },
    )
    return {"dir": d, "clips": clips, "run": str(run)}


@pytest.mark.slow
def test_latents_end_to_end(workdir, capsys):
    out = workdir["dir"] / "lat"
    rc = main(
        [
            "analyze",
            "latents",
            "--episode",
            *workdir["clips"],
            "--checkpoint",
            workdir["run"],
            "--encoder",
            "efficientnet-lite0@64",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    res = json.loads((out / "latents.json").read_text())
    enc = res["encoders"]["efficientnet-lite0@64"]
    for view in ("side", "wrist"):
        c = enc["curves"][view]
        a, b = (np.asarray(x) for x in c["per_episode"])
        # the static scene does not move the features; the square appears exactly once
        assert a.shape == (T - 1,) and np.count_nonzero(a) == 1 and a[2] > 0
        assert np.count_nonzero(b) == 1 and b[1] > 0
        np.testing.assert_allclose(c["mean"], (a + b) / 2, rtol=1e-6)
        np.testing.assert_allclose(c["std"], np.abs(a - b) / 2, rtol=1e-6, atol=1e-9)
    assert len(res["predictors"]) == 1
    p = next(iter(res["predictors"].values()))
    assert p["encoder"] == "efficientnet-lite0@64" and set(p["pred"]) == {"side", "wrist"}
    gt = np.asarray(p["gt"]["side"]["per_episode"][0])
    assert np.count_nonzero(gt) == 1  # the model-space ground truth moves only at the change too
    assert all(np.asarray(x).min() > 0 for x in p["pred"]["side"]["per_episode"])  # an untrained model moves
    for name in ("latents.png", "latents.pdf", "latents.csv", "latents_episodes.csv"):
        assert (out / name).stat().st_size > 1000 or name.endswith(".csv")
    rows = (out / "latents.csv").read_text().splitlines()
    assert rows[0].startswith("kind,label,encoder,view,series,step,mean,std,n")
    assert len(rows) == 1 + (T - 1) * (2 + 2 * 2)  # encoder x 2 views + predictor gt/pred x 2 views
    assert "predicted" in capsys.readouterr().out


@pytest.mark.slow
def test_patches_end_to_end(workdir):
    out = workdir["dir"] / "pat"
    rc = main(
        [
            "analyze",
            "patches",
            "--episode",
            workdir["clips"][0],
            "--t",
            "2",
            "--view",
            "wrist",
            "--patch",
            "1,2",
            "--checkpoint",
            workdir["run"],
            "--encoder",
            "efficientnet-lite0@64",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert rc == 0
    summary = json.loads((out / "patches.json").read_text())
    assert [s["label"] for s in summary["sources"]] == ["efficientnet-lite0@64", "run"]
    maps = np.load(out / "patches.npz")
    for label in ("efficientnet-lite0@64", "run"):
        m = maps[f"{label}/t"]
        assert m.shape == (4, 4) and m[1, 2] == 0 and (np.delete(m.ravel(), 6) > 0).all()
        assert maps[f"{label}/frames"].shape == (2, 64, 64, 3)
    assert "run/pred_t1" in maps and "efficientnet-lite0@64/pred_t1" not in maps
    assert not np.allclose(maps["run/t1"], maps["run/t"])  # the square appears at t+1 = 3
    assert (out / "patches.png").stat().st_size > 1000 and (out / "patches.pdf").stat().st_size > 1000


def test_data_module_episodes_and_clip_files(workdir):
    """A LeRobot dataset read through the data module (sampled at 4 FPS on its 15 Hz clock) and a clip
    of it written by `duet data clip` give the same frames and curves."""
    from duetwm.data.testing import write_lerobot

    root = workdir["dir"] / "lerobot"
    write_lerobot(root, lengths=(9, 13), h=32, w=48)
    out = workdir["dir"] / "pat_lr"
    rc = main(
        [
            "analyze",
            "patches",
            "--episode",
            f"{root}#1",
            "--t",
            "2",
            "--pixel",
            "47,0",
            "--encoder",
            "efficientnet-lite0@64",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    s = json.loads((out / "patches.json").read_text())
    assert s["frames"] == 4 and s["fps"] == pytest.approx(15 / 4)  # rows 0, 4, 8, 12
    assert s["sources"][0]["patch"] == [0, 3]
    clip = workdir["dir"] / "lr_clip.npz"
    assert main(["data", "clip", str(root), "--episode", "1", "--start", "0", "--frames", "4", "--out", str(clip)]) == 0
    lat_ep, lat_clip = workdir["dir"] / "lat_ep", workdir["dir"] / "lat_clip"
    base = ["analyze", "latents", "--encoder", "efficientnet-lite0@64", "--out"]
    assert main(base + [str(lat_ep), "--episode", f"{root}#1"]) == 0
    assert main(base + [str(lat_clip), "--episode", str(clip)]) == 0
    a, b = (json.loads((d / "latents.json").read_text()) for d in (lat_ep, lat_clip))
    assert a["episodes"][0]["rows"] == b["episodes"][0]["rows"] == [0, 4, 8, 12]
    assert b["episodes"][0]["fps"] == pytest.approx(15 / 4)
    # the same episode through a `duet data index` file (usable episodes only: the 9-row one is too short)
    from duetwm.data.config import IndexConfig
    from duetwm.data.index import build_index

    index = workdir["dir"] / "index.parquet"
    build_index(
        root, "lerobot", out=index, cfg=IndexConfig(frames=4, check_decode=False, filters=("length",)), progress=False
    )
    lat_ix = workdir["dir"] / "lat_ix"
    assert main(base + [str(lat_ix), "--episode", f"{index}#0"]) == 0
    c = json.loads((lat_ix / "latents.json").read_text())
    assert c["episodes"][0]["rows"] == [0, 4, 8, 12]
    for v in ("side", "wrist"):
        np.testing.assert_allclose(
            c["encoders"]["efficientnet-lite0@64"]["curves"][v]["mean"],
            a["encoders"]["efficientnet-lite0@64"]["curves"][v]["mean"],
            rtol=1e-5,
        )
    for v in ("side", "wrist"):
        ca = a["encoders"]["efficientnet-lite0@64"]["curves"][v]["mean"]
        cb = b["encoders"]["efficientnet-lite0@64"]["curves"][v]["mean"]
        np.testing.assert_allclose(ca, cb, rtol=1e-5)
        assert min(ca) > 0  # the row-coded frames change every step


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--t", "2", "--view", "wrist", "--patch", "4,0"], "outside the 4x4 patch grid"),
        (["--t", str(T - 1), "--view", "wrist", "--patch", "0,0"], "last frame"),
        (["--t", "1", "--view", "top", "--patch", "0,0"], "unknown view 'top'"),
        (["--t", "1", "--view", "side", "--patch", "a,b"], "comma-separated"),
    ],
)
def test_patches_bad_arguments(workdir, capsys, argv, message):
    rc = main(
        [
            "analyze",
            "patches",
            "--episode",
            workdir["clips"][0],
            "--encoder",
            "efficientnet-lite0@64",
            "--out",
            str(workdir["dir"] / "bad"),
            *argv,
        ]
    )
    assert rc == 2
    assert message in capsys.readouterr().err


def test_bad_episode_and_encoder_spec(workdir, capsys):
    assert (
        main(["analyze", "latents", "--episode", str(workdir["dir"] / "nope.npz"), "--out", str(workdir["dir"] / "x")])
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    bad = workdir["dir"] / "bad.npz"
    np.savez(
        bad, side=np.zeros((3, 8, 8, 3), np.uint8), wrist=np.zeros((2, 8, 8, 3), np.uint8), states=np.zeros((3, 7))
    )
    assert main(["analyze", "latents", "--episode", str(bad), "--out", str(workdir["dir"] / "x")]) == 2
    assert "must agree on T" in capsys.readouterr().err
    assert (
        main(
            [
                "analyze",
                "latents",
                "--episode",
                workdir["clips"][0],
                "--encoder",
                "resnet50",
                "--out",
                str(workdir["dir"] / "x"),
            ]
        )
        == 2
    )
    assert "NAME[@SIZE][=PATH]" in capsys.readouterr().err


def test_out_that_is_a_file_is_a_clear_error(workdir, capsys):
    f = workdir["dir"] / "not_a_dir"
    f.write_text("x")
    for cmd in (["latents"], ["patches", "--t", "1", "--view", "wrist", "--patch", "0,0"]):
        rc = main(
            ["analyze", *cmd, "--episode", workdir["clips"][0], "--encoder", "efficientnet-lite0@64", "--out", str(f)]
        )
        assert rc == 2
        assert "is not a directory" in capsys.readouterr().err
    assert f.read_text() == "x"
