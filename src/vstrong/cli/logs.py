"""``vstrong logs ...``: driving-log utilities."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import tyro

from vstrong.logs import validate


def check(
    log: Annotated[Path, tyro.conf.Positional],
    deep: bool = False,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> int:
    """Validate a driving log folder and print a summary.

    Runs the same checks as opening the log (log.yaml fields and format version, frame
    and pose tables, timestamps, poses, file existence and image sizes). Exits 1 and
    names the file and line of the first problem (on stderr) when the log is bad.

    Args:
        log: the log folder (holding log.yaml).
        deep: also decode every image, depth map and label, and check label ids against
            the ontology (slower: reads every file).
        json_output: print the report as JSON.
    """
    report = validate(log, deep=deep)
    if json_output:
        print(
            json.dumps(
                {
                    "path": str(report.path),
                    "ok": report.ok,
                    "error": None if report.error is None else str(report.error),
                    "warnings": report.warnings,
                    "summary": report.summary,
                },
                indent=2,
            )
        )
        return 0 if report.ok else 1
    if report.error is not None:
        print(f"FAIL {log}")
        # The dispatcher prints it as the one stderr line every command gives for bad
        # input, so scripts see the reason on stderr and the verdict on stdout.
        raise report.error
    print(f"OK   {log}")
    for key, value in report.summary.items():
        print(f"  {key:<15}{value}")
    for w in report.warnings:
        print(f"  warning: {w}")
    return 0
