"""``gcs bench``: the performance benchmarks (benchmarks/ in the source checkout).

``gcs bench [NAMES...] [--quick] [--out DIR]`` runs the named benchmarks (default: all five,
in order: controllers, pipeline, jitter, lockstep, logging), prints a table per benchmark and
writes ``DIR/<name>.json`` (default ``bench-results/``). ``--quick`` only proves that each runs
(short, one repeat); figures worth comparing come from a full run on an otherwise idle machine.
``gcs bench --write-readme`` writes benchmarks/README.md's figures from the JSON in ``DIR``
(:mod:`benchmarks.readme`); given NAMES, it runs them first.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from gcs.wire.console import exit_codes_epilog
from gcs.wire.errors import UserFacingError, did_you_mean

_ROOT = Path(__file__).resolve().parents[2]  # the source checkout: gcs/cli/bench.py -> .


class BenchUsageError(UserFacingError, ValueError):
    """Unknown benchmark names, or no benchmarks/ folder to run them from."""


def _benchmarks_importable() -> None:
    if not (_ROOT / "benchmarks" / "common.py").is_file():
        raise BenchUsageError(f"gcs bench runs the benchmarks/ folder of a source checkout; there is none at "
                              f"{_ROOT / 'benchmarks'} (install with pip install -e from the repository)")
    if str(_ROOT) not in sys.path:
        sys.path.insert(0, str(_ROOT))


#: The ``Exit codes`` section of the command's help.
EXIT_CODES = exit_codes_epilog(0, 1, 2, notes={
    0: "every benchmark ran (targets missed are reported, not failures); --write-readme: the README written",
    1: "a benchmark failed (its JSON says why)",
    2: "an unknown benchmark name, no benchmarks/ folder to run them from, or (--write-readme) no results "
       "to write or a README without its figures block"})


def bench(
    names: Annotated[list[str] | None, typer.Argument(help="Benchmarks to run: controllers, pipeline, jitter, lockstep, logging. (default: all)")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Short runs, one repeat: proves each benchmark runs; the figures are not worth comparing.")] = False,
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Folder for the JSON results (one <name>.json per benchmark).")] = Path("bench-results"),
    repeats: Annotated[int | None, typer.Option("--repeats", min=1, max=20, help="Runs of each measurement. (default: 3, 1 with --quick)")] = None,
    wait_idle: Annotated[float, typer.Option("--wait-idle", min=0.0, max=3600.0, help="Before each benchmark, wait up to this many seconds for the machine to be under 25 % busy.")] = 0.0,
    write_readme: Annotated[bool, typer.Option("--write-readme", help="Write the figures of benchmarks/README.md from the JSON in --out (every benchmark found there, with its machine and date). Runs nothing unless NAMES are given, then runs them first.")] = False,
    readme: Annotated[Path | None, typer.Option("--readme", metavar="FILE", help="The README whose figures --write-readme writes. (default: benchmarks/README.md of the checkout)")] = None,
) -> int:
    """Run the performance benchmarks: print a table per benchmark and write JSON."""
    _benchmarks_importable()
    from benchmarks import NAMES
    from benchmarks.common import run_benchmarks

    if write_readme and not names:
        return _write_readme(out, readme)
    chosen = list(names or NAMES)
    unknown = [n for n in chosen if n not in NAMES]
    if unknown:
        raise BenchUsageError(f"unknown benchmark(s) {', '.join(unknown)}{did_you_mean(unknown[0], NAMES)}; "
                              f"choose from {', '.join(NAMES)}")
    if out.exists() and not out.is_dir():
        raise BenchUsageError(f"--out {out} is a file: give a folder for the JSON results")
    records = run_benchmarks(chosen, quick=quick, out_dir=out, repeats=repeats, wait_idle_s=wait_idle)
    failed = [r["benchmark"] for r in records if r.get("error")]
    if failed:
        typer.echo(f"failed: {', '.join(failed)} (see the JSON in {out})", err=True)
        return 1
    return _write_readme(out, readme) if write_readme else 0


def _write_readme(results: Path, readme: Path | None) -> int:
    from benchmarks.readme import ReadmeError, write_readme

    target = readme if readme is not None else _ROOT / "benchmarks" / "README.md"
    try:
        written = write_readme(results, target)
    except ReadmeError as exc:
        raise BenchUsageError(str(exc)) from None
    typer.echo(f"wrote the figures of {written} from {results}")
    return 0
