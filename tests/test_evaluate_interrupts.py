"""train.evaluate's output folder and interruptions: a non-empty folder is refused unless
overwritten (and then only the report's own files go), and a run stopped at any phase
(episodes, figures; Ctrl-C, SIGTERM, SIGINT in a background job) still leaves a report."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from platoon_gym.train import evaluate as ev
from platoon_gym.train import report, suites
from platoon_gym.train.report_folder import OutputFolderError, owned_files

ROOT = Path(__file__).resolve().parents[1]
#: one scenario, two cases: seconds per run
TINY = dataclasses.replace(suites.SUITES["quick"], scenarios=("hard_brake",), orderings=("descending",),
                           limits=("tight",), n_trucks=(4,), seeds=(0, 1))


def _report_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in owned_files(out)}


def test_a_non_empty_output_is_refused_and_overwrite_removes_only_the_reports_files(tmp_path):
    out = tmp_path / "report"
    ev.evaluate(["acc"], TINY, output=out, gifs=False)
    first = _report_files(out)
    assert "report.md" in first and any(name.startswith("figures/") for name in first)
    (out / "notes.txt").write_text("mine")
    (out / "figures" / "sketch.svg").write_text("mine too")
    (out / "figures" / "old_run_only.png").write_bytes(b"a figure no new report makes")

    with pytest.raises(OutputFolderError, match="not empty.*--overwrite"):
        ev.evaluate(["acc"], TINY, output=out, gifs=False)
    with pytest.raises(SystemExit, match="error: output folder .*not empty"):
        ev.main(["--policies", "acc", "--suite", "quick", "--no-gif", "--no-progress", "-o", str(out)])
    assert _report_files(out) == {**first, "figures/old_run_only.png": b"a figure no new report makes"}

    ev.evaluate(["static_feedback"], TINY, output=out, gifs=False, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine" and (out / "figures" / "sketch.svg").exists()
    assert not (out / "figures" / "old_run_only.png").exists()
    assert "static_feedback" in (out / "report.md").read_text()
    assert not any(p.name.startswith("timeseries_acc_") for p in (out / "figures").iterdir())


def test_a_run_refused_after_the_folder_check_leaves_the_earlier_report(tmp_path):
    out = tmp_path / "report"
    ev.evaluate(["acc"], TINY, output=out, gifs=False)
    before = _report_files(out)
    with pytest.raises(ValueError, match="no_such_policy"):
        ev.evaluate(["no_such_policy"], TINY, output=out, gifs=False, overwrite=True)
    assert _report_files(out) == before
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        ev.evaluate(["acc"], TINY, output=tmp_path / "a_file", gifs=False)


def test_an_interrupt_while_the_figures_are_drawn_still_writes_the_report(tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "_comparison_figure", interrupted)
    result = ev.evaluate(["acc"], TINY, output=tmp_path, gifs=False, batched=False)  # figures drawn here
    assert result.partial
    text = (tmp_path / "report.md").read_text()
    assert "PARTIAL REPORT" in text and "interrupted while drawing the figures" in text
    linked = [line.split("(figures/")[1].rstrip(")") for line in text.splitlines() if "](figures/" in line]
    assert linked and all((tmp_path / "figures" / name).is_file() for name in linked)
    assert not any("comparison_" in name for name in linked)
    assert json.loads((tmp_path / "metrics.json").read_text())["meta"]["partial"] is True
    assert not [p for p in tmp_path.rglob("*") if ".partial" in p.name]  # no temporary file left behind


def _wait_for_episodes(log: Path, process: subprocess.Popen, stderr: Path, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.is_file() and log.read_text().count("\n") >= 1:
            return
        if process.poll() is not None:
            pytest.fail(f"the evaluation ended (rc {process.returncode}) before it could be interrupted: "
                        f"{stderr.read_text()[-2000:]}")
        time.sleep(0.2)
    process.kill()
    pytest.fail("no episode finished in time")


@pytest.mark.parametrize("sig, background", [(signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["sigterm", "sigint_in_a_background_job"])
def test_the_command_line_stops_on_a_signal_with_a_partial_report(tmp_path, sig, background):
    """A background job starts with SIGINT ignored (as a shell's ``&`` does); evaluate still takes it."""
    out, stderr = tmp_path / "report", tmp_path / "stderr.txt"

    def ignore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    # output to a file, not a pipe: reading a pipe would wait for every process that holds it
    with open(stderr, "wb") as err:
        process = subprocess.Popen(
            [sys.executable, "-m", "platoon_gym.train.evaluate", "--policies", "acc", "cacc", "--suite", "default",
             "--seeds", *map(str, range(6)),  # long enough that the signal lands mid-run
             "--no-gif", "--no-progress", "-o", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err,
            preexec_fn=ignore_sigint if background else None, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    _wait_for_episodes(out / "results.jsonl", process, stderr)
    process.send_signal(sig)
    try:
        rc = process.wait(timeout=300)  # the partial report is written first (figures of the kept cases)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        pytest.fail(f"{sig.name} did not stop the evaluation")
    assert rc == 130, stderr.read_text()[-2000:]
    assert (out / "report.md").is_file(), stderr.read_text()[-3000:]
    assert "PARTIAL REPORT" in (out / "report.md").read_text()
    meta = json.loads((out / "metrics.json").read_text())
    # acc, cacc and the optimum per case
    assert meta["meta"]["partial"] is True and 0 < len(meta["episodes"]) < meta["meta"]["n_cases"] * 3
