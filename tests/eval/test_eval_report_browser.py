"""``report.html`` of a real ``duet eval`` in a real headless browser (Debian's Chromium, which
``scripts/setup.sh`` installs): the page loads, shows the results table and plays an episode's video."""

import shutil
import subprocess

import pytest

from duetwm.cli import main

PROBE = """<script>
window.addEventListener('load', () => {
  const v = document.querySelector('video'), rows = document.querySelectorAll('#overall tr').length;
  v.addEventListener('timeupdate', () => {
    if (v.currentTime > 0) document.title = `played rows=${rows} width=${v.videoWidth} t=${v.currentTime.toFixed(2)}`;
  });
  v.addEventListener('error', () => { document.title = 'video error ' + (v.error && v.error.code); });
  v.play().catch(e => { document.title = 'play failed ' + e; });
});
</script></body>"""


@pytest.mark.slow
def test_report_loads_shows_the_table_and_plays_a_video_in_chromium(tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("chromium is not installed (scripts/setup.sh installs Debian's package)")
    out = tmp_path / "res"
    argv = ["eval", "--planner", "oracle", "--planner", "zero", "--suite", "reach", "--tasks", "reach_apple"]
    assert main([*argv, "--runs", "1", "--max-steps", "6", "--video", "all", "--out", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert page.count("<video") == 2 and "<table id='overall'>" in page
    (out / "probe.html").write_text(page.replace("</body>", PROBE))  # the report plus a script that plays it
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--autoplay-policy=no-user-gesture-required"]
    dom = subprocess.run(
        [chromium, *flags, "--virtual-time-budget=15000", "--dump-dom", (out / "probe.html").as_uri()],
        capture_output=True,
        text=True,
        timeout=180,
    ).stdout
    title = dom.split("<title>")[1].split("</title>")[0]
    assert title.startswith("played rows=3 width=") and float(title.rsplit("t=", 1)[1]) > 0, title
    shot = tmp_path / "report.png"
    subprocess.run(
        [chromium, *flags, "--window-size=1200,1400", f"--screenshot={shot}", (out / "report.html").as_uri()],
        capture_output=True,
        timeout=180,
    )
    assert shot.stat().st_size > 20_000  # a rendered page, not a blank one
