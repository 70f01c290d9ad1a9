"""The hardening figures (issue 19, part 9) in one file: bench/results/harden.json.

Each part is measured by the code that holds it up, run here as CI runs it:
- fuzz, authz, tus_cut, hostile, deletion: their pytest modules, with a junit report whose
  per-case properties (the statuses, cells, uploads, leftovers the tests record) are summed;
- load and privacy: bench/load.py and bench/privacy.py, whose JSON is folded in.

`make harden` measures the parts that CI does not run on every push (tus_cut, load, privacy);
`--parts all` measures every part. Parts not measured in a run keep their last figures, each
stamped with the commit and time it was measured at, so the file never mixes figures silently.

    .venv/bin/python bench/harden.py                  # tus_cut, load, privacy
    .venv/bin/python bench/harden.py --parts all      # + fuzz, authz, hostile, deletion
"""

import argparse
import json
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS = REPO_ROOT / "bench" / "results"
OUT = RESULTS / "harden.json"
WORK = REPO_ROOT / "var" / "harden"
console = Console()


@dataclass
class Case:
    """One junit testcase: its outcome and the properties the test recorded."""

    name: str
    outcome: str  # passed | failed | skipped
    message: str = ""
    properties: list[tuple[str, str]] = field(default_factory=list)

    def values(self, name: str) -> list[str]:
        return [v for k, v in self.properties if k == name]


def run_pytest(module: str, extra_env: dict[str, str] | None = None) -> list[Case]:
    """Run one test module (slow tests included) and read back its junit report."""
    WORK.mkdir(parents=True, exist_ok=True)
    report = WORK / (Path(module).stem + ".xml")
    report.unlink(missing_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        module,
        f"--junitxml={report}",
        # Per-case properties (record_property) are only written by the xunit1 family.
        "-o",
        "junit_family=xunit1",
        "--timeout",
        "1800",
    ]
    env = {**os.environ, **(extra_env or {})}
    console.print(f"[bold]pytest {module}[/]")
    subprocess.run(cmd, cwd=REPO_ROOT, env=env, check=False)
    if not report.is_file():
        raise SystemExit(f"pytest wrote no report for {module}")
    return read_junit(report)


def read_junit(path: Path) -> list[Case]:
    cases = []
    for node in ET.parse(path).getroot().iter("testcase"):
        outcome, message = "passed", ""
        for tag in ("failure", "error"):
            bad = node.find(tag)
            if bad is not None:
                outcome, message = "failed", bad.get("message", "")
        if node.find("skipped") is not None:
            outcome = "skipped"
        props = [(p.get("name", ""), p.get("value", "")) for p in node.iter("property")]
        cases.append(Case(node.get("name", ""), outcome, message, props))
    return cases


def _total(cases: list[Case], name: str) -> int:
    return sum(int(float(v)) for c in cases for v in c.values(name))


def _failed(cases: list[Case]) -> int:
    return sum(c.outcome == "failed" for c in cases)


def _skipped(cases: list[Case]) -> int:
    return sum(c.outcome == "skipped" for c in cases)


def fuzz() -> dict[str, Any]:
    cases = run_pytest("tests/app/test_fuzz.py")
    statuses = [int(v) for c in cases for v in c.values("status")]
    violations = [v for c in cases for v in c.values("violation")]
    server_errors = [v for v in violations if "Server error" in v or "500" in v]
    return {
        # Test ids are test_fuzzed_api[GET /v1/drives][caller].
        "operations": len({c.name.split("[")[1].rstrip("]") for c in cases if "[" in c.name}),
        "tests": len(cases),
        "cases": len(statuses) + len(violations),
        "5xx": sum(s >= 500 for s in statuses) + len(server_errors),
        "schema_violations": len(violations) - len(server_errors),
        "failed_tests": _failed(cases),
        "skipped": _skipped(cases),
    }


def authz() -> dict[str, Any]:
    # The trained test world, built once and kept between runs (or the one the caller names).
    served = os.environ.get("NAVLOC_TEST_SERVED_DIR") or str(WORK / "served")
    cases = run_pytest("tests/app/test_roles.py", {"NAVLOC_TEST_SERVED_DIR": served})
    routes = [c for c in cases if c.values("cells")]
    return {
        "routes": len(routes),
        "cells": _total(cases, "cells"),
        "failures": _total(cases, "wrong") + _failed(cases),
        "skipped": _skipped(cases),
    }


def tus_cut() -> dict[str, Any]:
    cases = run_pytest("tests/app/test_cut_uploads.py")
    return {
        "uploads": _total(cases, "uploads"),
        "resumed_ok": _total(cases, "resumed_ok"),
        "sha_mismatch": _total(cases, "sha_mismatch"),
        "incomplete": _total(cases, "incomplete"),
        "orphans": _total(cases, "orphans"),
        "failed_tests": _failed(cases),
        "skipped": _skipped(cases),
    }


def hostile() -> dict[str, Any]:
    cases = run_pytest("tests/app/test_hostile_files.py")
    statuses = [int(v) for c in cases for v in c.values("status")]
    rss = [float(v) for c in cases for v in c.values("rss_growth_mib")]
    child = [float(v) for c in cases for v in c.values("children_peak_mib")]
    return {
        "items": len(cases),
        "clear_4xx_or_failed_job": sum(c.outcome == "passed" for c in cases),
        "crashes": sum(s >= 500 for s in statuses) + _failed(cases),
        "max_rss_mib": max(rss, default=0.0),
        "max_parser_child_rss_mib": max(child, default=0.0),
        "files_outside_root": _total(cases, "files_outside_root"),
        "skipped": _skipped(cases),
    }


def deletion() -> dict[str, Any]:
    module = REPO_ROOT / "tests" / "app" / "test_deletion.py"
    if not module.is_file():
        raise SystemExit("tests/app/test_deletion.py is missing: deletion cannot be measured")
    cases = run_pytest(str(module.relative_to(REPO_ROOT)))
    return {
        "tests": len(cases),
        "leftover_objects": _total(cases, "leftover_objects") + _failed(cases),
        "failed_tests": _failed(cases),
        "skipped": _skipped(cases),
    }


def _bench_json(script: str, result: str, args: list[str]) -> dict[str, Any]:
    console.print(f"[bold]{script} {' '.join(args)}[/]")
    subprocess.run([sys.executable, script, *args], cwd=REPO_ROOT, check=True)
    data: dict[str, Any] = json.loads((RESULTS / result).read_text())
    return data


def load() -> dict[str, Any]:
    data = _bench_json("bench/load.py", "load.json", [])
    return load_figures(data)


def load_figures(data: dict[str, Any]) -> dict[str, Any]:
    keep = (
        "phones",
        "errors",
        "lost_jobs",
        "duplicated_jobs",
        "max_get_p99_loaded_over_idle",
        "goal_met",
        "load_average_at_start",
        "kinds",
    )
    return {k: data[k] for k in keep if k in data}


def privacy() -> dict[str, Any]:
    return privacy_figures(_bench_json("bench/privacy.py", "privacy.json", []))


def privacy_figures(data: dict[str, Any]) -> dict[str, Any]:
    keep = ("faces_recall", "plates_recall", "images", "faces", "plates", "missed")
    return {k: data[k] for k in keep if k in data}


PARTS: dict[str, Callable[[], dict[str, Any]]] = {
    "fuzz": fuzz,
    "authz": authz,
    "tus_cut": tus_cut,
    "hostile": hostile,
    "load": load,
    "privacy": privacy,
    "deletion": deletion,
}
DEFAULT_PARTS = ("tus_cut", "load", "privacy")  # the ones CI does not run on every push
# --reuse: these parts' own benchmarks wrote their JSON already (same commit): fold it in.
REUSABLE: dict[str, tuple[str, Callable[[dict[str, Any]], dict[str, Any]]]] = {
    "load": ("load.json", load_figures),
    "privacy": ("privacy.json", privacy_figures),
}


def _commit() -> str:
    out = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True
    )
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return out.stdout.strip() + ("+dirty" if dirty else "")


def _show(figures: dict[str, Any]) -> None:
    table = Table(title="bench/results/harden.json")
    table.add_column("part")
    table.add_column("figures")
    table.add_column("measured")
    for part, entry in figures.items():
        shown = {k: v for k, v in entry.items() if k not in ("measured_at", "commit", "s")}
        text = json.dumps(shown)
        table.add_row(part, text[:200] + ("…" if len(text) > 200 else ""), entry["measured_at"])
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--parts",
        default=",".join(DEFAULT_PARTS),
        help=f"comma-separated, of {', '.join(PARTS)}; or 'all'",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="take load and privacy from bench/results/{load,privacy}.json instead of rerunning",
    )
    args = parser.parse_args()
    parts = list(PARTS) if args.parts == "all" else args.parts.split(",")
    unknown = set(parts) - set(PARTS)
    if unknown:
        parser.error(f"unknown parts {sorted(unknown)}; choose from {', '.join(PARTS)}")
    figures: dict[str, Any] = json.loads(OUT.read_text()) if OUT.is_file() else {}
    commit = _commit()
    for part in parts:
        started = time.monotonic()
        if args.reuse and part in REUSABLE:
            name, figures_of = REUSABLE[part]
            entry = figures_of(json.loads((RESULTS / name).read_text()))
            entry["source"] = f"bench/results/{name}"
        else:
            entry = PARTS[part]()
        entry["s"] = round(time.monotonic() - started, 1)
        entry["commit"] = commit
        entry["measured_at"] = datetime.now(UTC).isoformat(timespec="seconds")
        figures[part] = entry
        OUT.write_text(json.dumps(figures, indent=1) + "\n")  # after each part: resumable
    _show({p: figures[p] for p in PARTS if p in figures})


if __name__ == "__main__":
    main()
