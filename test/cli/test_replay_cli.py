"""hi2gsloc-replay's command line: exit codes, one-line errors naming the bad input, and the printed summary.

The localizer is the scripted stand-in of test/evaluation/test_replay.py (patched in where the CLI builds the real
one), so this file tests the CLI's plumbing; test_replay.py covers the replay itself in both modes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import hi2gsloc_ros.evaluation.replay as replay_mod
from hi2gsloc_ros.cli.replay import main
from test.evaluation.test_replay import GSD, ScriptedLocalizer, write_bag

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def setup(tmp_path, monkeypatch):
    mdir = tmp_path / "map"
    mdir.mkdir()
    (mdir / "map.yaml").write_text(f"format_version: 1\nextra:\n  gsd_m: {GSD}\n")
    bag = write_bag(tmp_path / "flight")
    monkeypatch.setattr(replay_mod, "make_localizer", lambda cfg: ScriptedLocalizer())
    return mdir, bag, tmp_path


def run_cli(args, capsys):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line_error(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("hi2gsloc-replay: error: ")
    return lines[0]


def test_success_prints_summary_and_writes_report(setup, capsys):
    mdir, bag, tmp = setup
    rc, out, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--no-progress"], capsys)
    assert rc == 0, err
    assert "valid 4, unreliable 1, failed 1, valid-but-wrong 1" in out
    assert f"report: {tmp / 'rep' / 'report.md'}" in out
    m = json.loads((tmp / "rep" / "metrics.json").read_text())
    assert m["counts"]["valid"] == 4 and m["gsd_m"] == GSD


def test_output_exists_exit_2_then_force(setup, capsys):
    mdir, bag, tmp = setup
    (tmp / "rep").mkdir()
    rc, _, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--no-progress"], capsys)
    assert rc == 2 and "already exists (pass --force" in one_line_error(err)
    rc, _, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--no-progress", "--force"], capsys)
    assert rc == 0, err


def test_missing_topic_lists_bag_topics(setup, capsys):
    mdir, bag, tmp = setup
    rc, _, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--image-topic", "/nope"], capsys)
    line = one_line_error(err)
    assert rc == 2 and "'/nope'" in line and "/camera/image_raw (sensor_msgs/msg/Image)" in line
    assert "/ground_truth/pose (geometry_msgs/msg/PoseStamped)" in line


def test_corrupt_and_missing_bag(setup, capsys):
    mdir, bag, tmp = setup
    junk = tmp / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("rosbag2_bagfile_information: [not, a, bag\n")
    rc, _, err = run_cli(["--map", mdir, "--bag", junk, "--out", tmp / "rep"], capsys)
    assert rc == 2 and "junk" in one_line_error(err)
    rc, _, err = run_cli(["--map", mdir, "--bag", tmp / "nobag", "--out", tmp / "rep"], capsys)
    assert rc == 2 and "nobag does not exist" in one_line_error(err)
    assert not (tmp / "rep").exists()


def test_missing_map_and_bad_ground_truth(setup, capsys):
    mdir, bag, tmp = setup
    rc, _, err = run_cli(["--map", tmp / "nomap", "--bag", bag, "--out", tmp / "rep"], capsys)
    assert rc == 2 and "map directory" in one_line_error(err) and "nomap" in err
    rc, _, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--gt-tum", tmp / "gt.tum"], capsys)
    assert rc == 2 and "gt.tum does not exist" in one_line_error(err)


def test_no_ground_truth_topic_in_bag(setup, capsys):
    mdir, _, tmp = setup
    bag = write_bag(tmp / "nogt", with_gt=False)
    rc, out, err = run_cli(["--map", mdir, "--bag", bag, "--out", tmp / "rep", "--no-progress"], capsys)
    assert rc == 0, err
    assert "accuracy: no ground truth" in out
    assert "no ground truth" in (tmp / "rep" / "report.md").read_text()


def test_console_help_runs():
    """The module runs as a program (what the hi2gsloc-replay console script calls)."""
    r = subprocess.run([sys.executable, "-m", "hi2gsloc_ros.cli.replay", "--help"], capture_output=True, text=True,
                       cwd=REPO, timeout=60)
    assert r.returncode == 0 and "--through-ros" in r.stdout and "--gt-tum" in r.stdout
