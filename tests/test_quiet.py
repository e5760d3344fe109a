"""The known-harmless third-party noise is silenced (``duetwm.quiet``), and nothing else is."""

import logging
import subprocess
import sys

from duetwm import quiet


def test_robosuite_filter_drops_only_the_known_lines():
    rec = lambda level, msg: logging.LogRecord("robosuite_logs", level, "x.py", 1, msg, None, None)  # noqa: E731
    f = quiet._DropRobosuiteNoise()
    for msg in quiet.ROBOSUITE_HARMLESS:
        assert not f.filter(rec(logging.WARNING, msg + " and the rest of the line"))
    assert not f.filter(rec(logging.INFO, "Loading controller configuration from: ..."))
    assert f.filter(rec(logging.WARNING, "Could not load the model file apple.xml"))
    assert f.filter(rec(logging.ERROR, "No private macro file found!"))  # an error is never hidden


def test_importing_robosuite_through_duetwm_is_quiet_but_real_warnings_pass():
    code = (
        "import duetwm.sim, robosuite, logging, warnings\n"
        "logging.getLogger('robosuite_logs').warning('a real robosuite problem')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "a real robosuite problem" in proc.stderr
    for line in ("private macro file", "robosuite_models", "mink-based"):
        assert line not in proc.stderr
    assert proc.stderr.count("[robosuite WARNING]") == 1


def test_transformers_loading_bar_is_hidden_and_other_bars_are_not(capfd):
    from transformers.utils.logging import tqdm

    quiet.quiet_transformers()
    for _ in tqdm(range(3), desc="Loading weights"):
        pass
    for _ in tqdm(range(3), desc="Downloading"):
        pass
    err = capfd.readouterr().err
    assert "Loading weights" not in err and "Downloading" in err
