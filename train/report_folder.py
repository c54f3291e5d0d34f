"""The folder a report is written into: what the report owns there, and the rule that
an evaluation never mixes its files with another run's.

``train.evaluate`` refuses a folder that holds anything unless told to overwrite it,
and then removes only the files a report writes (:data:`REPORT_FILES`, and the
figures and animations in :data:`REPORT_FOLDERS`); anything else the user put there
stays. Without that rule a second run into the same folder would leave the first
run's figures and animations beside the new tables, and report.md would link a
mixture of both.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["REPORT_FILES", "REPORT_FOLDERS", "OutputFolderError", "check_report_folder", "owned_files",
           "prepare_report_folder"]

#: the files of a report at the top of its folder
REPORT_FILES = ("report.md", "metrics.csv", "metrics.json", "results.jsonl")
#: sub-folder -> the suffix of the files the report writes there
REPORT_FOLDERS = {"figures": ".png", "gifs": ".gif"}


class OutputFolderError(ValueError):
    """The output folder exists and is not empty, and overwriting was not asked for."""


def owned_files(out: Path) -> list[Path]:
    """The files in ``out`` that a report writes (and an overwrite removes)."""
    files = [out / name for name in REPORT_FILES if (out / name).is_file()]
    for folder, suffix in REPORT_FOLDERS.items():
        if (out / folder).is_dir():
            files += sorted(p for p in (out / folder).iterdir() if p.is_file() and p.suffix == suffix)
    return files


def check_report_folder(out: Path | str, overwrite: bool = False) -> None:
    """Raise :class:`OutputFolderError` naming ``out`` if it holds anything and ``overwrite`` is
    False, and ValueError if it is a file; changes nothing (called before any work is done)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output {str(out)!r} is a file, not a folder")
    if not overwrite and out.is_dir() and any(out.iterdir()):
        raise OutputFolderError(
            f"output folder {str(out)!r} is not empty; choose another folder (-o), or pass --overwrite "
            "(overwrite=True) to replace the report there (only the report's own files are removed)")


def prepare_report_folder(out: Path | str, overwrite: bool = False) -> Path:
    """Make ``out`` ready for a new report: create it, or check it is empty, or (``overwrite``)
    remove the files an earlier report left there (:func:`check_report_folder`'s errors)."""
    out = Path(out)
    check_report_folder(out, overwrite)
    if out.is_dir():
        for path in owned_files(out):
            path.unlink()
        for folder in REPORT_FOLDERS:
            if (out / folder).is_dir() and not any((out / folder).iterdir()):
                (out / folder).rmdir()
    out.mkdir(parents=True, exist_ok=True)
    return out
