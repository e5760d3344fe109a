"""``duet encode`` / ``duet train`` through the real command line, and its errors."""

import json

from _train_helpers import tiny_config

from duetwm.cli import main


def test_duet_encode_and_train_commands(tiny_data, tmp_path, capsys, monkeypatch):
    cfg = tiny_config(tiny_data, steps=2, warmup_steps=1, anneal_steps=1, log_every=1, val_every=2, ckpt_every=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(cfg.to_yaml())
    assert (
        main(["encode", "--config", str(path), "--out", str(tmp_path / "cache"), "--device", "cpu", "--no-progress"])
        == 0
    )
    assert "60 frames x 2 views of 6 episodes" in capsys.readouterr().out
    rc = main(
        [
            "train",
            "--config",
            str(path),
            "--data",
            f"lerobot:{tiny_data}",
            "--cache",
            str(tmp_path / "cache"),
            "--out",
            str(tmp_path / "run"),
            "--device",
            "cpu",
            "--no-progress",
            "--json",
        ]
    )
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == 2 and s["cache"] == str(tmp_path / "cache") and s["checkpoint"].endswith("step_00000002")
    # resume of a finished run does nothing more and says so in its summary; cores that other processes
    # keep busy are named before the job starts
    monkeypatch.setattr("duetwm.doctor.busy_cores", lambda sample_s=0.5: 1.7)
    assert (
        main(
            [
                "train",
                "--config",
                str(path),
                "--cache",
                str(tmp_path / "cache"),
                "--out",
                str(tmp_path / "run"),
                "--device",
                "cpu",
                "--no-progress",
                "--resume",
            ]
        )
        == 0
    )
    out = capsys.readouterr()
    assert "trained to step 2/2 (resumed at step 2)" in out.out
    assert "duet train: warning: other processes keep 1.7 of the" in out.err


def test_bad_input_exits_with_a_clear_error(tiny_data, tmp_path, capsys):
    cfg = tiny_config(tiny_data, steps=2, warmup_steps=1, anneal_steps=1)
    path = tmp_path / "tiny.yaml"
    path.write_text(cfg.to_yaml())
    assert main(["train", "--config", str(path), "--data", "parquet:/x", "--out", str(tmp_path / "r")]) == 2
    assert "unknown format 'parquet'" in capsys.readouterr().err
    assert (
        main(
            ["train", "--config", str(path), "--cache", str(tmp_path), "--out", str(tmp_path / "r"), "--device", "cpu"]
        )
        == 2
    )
    assert "not a feature cache" in capsys.readouterr().err
    assert main(["train", "--config", str(path), "--device", "cuda:0", "--out", str(tmp_path / "r")]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
    for n in ("0", "-1"):  # used to "train" zero steps and report success
        assert (
            main(["train", "--config", str(path), "--max-steps", n, "--out", str(tmp_path / "r0"), "--device", "cpu"])
            == 2
        )
        assert "must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "r0").exists()


def test_set_overrides_reach_the_run_and_its_written_config(tiny_data, tmp_path, capsys):
    import yaml

    path = tmp_path / "tiny.yaml"
    path.write_text(tiny_config(tiny_data).to_yaml())  # 10 steps, lr 1e-3
    cache, run = str(tmp_path / "cache"), str(tmp_path / "run")
    common = ["--config", str(path), "--device", "cpu", "--no-progress"]
    assert main(["encode", *common, "--out", cache, "--set", "encoder.batch_size=7"]) == 0
    assert yaml.safe_load((tmp_path / "cache" / "config.yaml").read_text())["encoder"]["batch_size"] == 7
    capsys.readouterr()
    sets = ["--set", "train.steps=3", "--set", "train.lr=5e-4", "--set", "train.warmup_steps=1"]
    sets += ["--set", "train.anneal_steps=1", "--set", "train.ckpt_every=3", "--set", "name=over"]
    assert main(["train", *common, "--cache", cache, "--out", run, "--json", *sets, "--set", "train.val_every=3"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 3
    written = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert (written["name"], written["train"]["steps"], written["train"]["lr"]) == ("over", 3, 5e-4)
    assert written["encoder"]["batch_size"] == 64  # the encode run's override is not the train run's
    assert main(["train", *common, "--out", run, "--set", "train.stepz=3"]) == 2
    assert "unknown config field(s) ['train.stepz']" in capsys.readouterr().err
    assert main(["train", *common, "--out", run, "--set", "train.lr=fast"]) == 2
    assert "config field 'train.lr' = 'fast': expected a number" in capsys.readouterr().err
