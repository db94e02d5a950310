#!/usr/bin/env python3
"""Regenerates the README's performance table from criterion's output.

    cargo bench -p magcal-core          # every bench of crates/magcal-core/benches
    python3 tools/perf_table.py [--target DIR] [--readme README.md] [--machine TEXT]

Reads target/criterion/<group>/<function>/new/estimates.json (the last run of each bench;
CARGO_TARGET_DIR or --target for another target directory) and writes, between the lines
`<!-- perf-table:begin -->` and `<!-- perf-table:end -->` of the README, one row per bench:
group, function, what was measured (the benchmarking thread's CPU time when the bench file
configures criterion with benches/cpu_time, else wall time), the mean and its 95 %
confidence interval, and when the bench was run.
Benches are found, not listed here: whatever crates/magcal-core/benches defines and
criterion has run appears. --check exits 1 when the README's table differs from what would
be written (for CI or a pre-commit check); --machine names the machine the figures were
taken on (default: the CPU model from /proc/cpuinfo and the core count).
"""

import argparse
import datetime
import json
import os
import re
import sys
from pathlib import Path

BEGIN = "<!-- perf-table:begin -->"
END = "<!-- perf-table:end -->"
ROOT = Path(__file__).resolve().parent.parent
BENCH_SOURCES = ROOT / "crates" / "magcal-core" / "benches"


def fail(message):
    print(f"perf_table: {message}", file=sys.stderr)
    sys.exit(1)


def human(ns):
    for unit, scale in (("s", 1e9), ("ms", 1e6), ("µs", 1e3)):
        if ns >= scale:
            return f"{ns / scale:.3g} {unit}"
    return f"{ns:.3g} ns"


def measurements_of_sources():
    """Per bench file, what its criterion measures: "CPU time" when it is configured with the
    thread CPU clock of benches/cpu_time (`config = cpu_time::criterion()`), else "wall time"
    (criterion's default)."""
    return {
        path.stem: "CPU time" if "cpu_time::criterion()" in path.read_text(encoding="utf-8")
        else "wall time"
        for path in sorted(BENCH_SOURCES.glob("*.rs"))
    }


def groups_of_sources():
    """Group names the bench sources declare, so that each row names the file it comes from."""
    owners = {}
    for path in sorted(BENCH_SOURCES.glob("*.rs")):
        text = path.read_text(encoding="utf-8")
        for name in re.findall(r'benchmark_group\(\s*"([^"]+)"', text):
            owners[name] = path.stem
        # Groups named through a variable (bench_rig(c, "group", …)): any string literal that
        # criterion turned into a directory is matched below against these.
        for name in re.findall(r'"([a-z0-9_]+)"', text):
            owners.setdefault(name, path.stem)
    return owners


def read_benches(criterion, owners):
    """(group, function, mean, low, high, when) of every bench whose group a bench source
    declares (output left by a bench since removed is skipped; a function taking a parameter,
    criterion's `group/function/parameter`, is named `function/parameter`)."""
    rows, skipped = [], set()
    for estimates in sorted(criterion.rglob("new/estimates.json")):
        parts = estimates.relative_to(criterion).parts[:-2]
        if len(parts) < 2 or parts[0] == "report":
            continue
        group, function = parts[0], "/".join(parts[1:])
        benchmark = estimates.parent / "benchmark.json"
        if benchmark.exists():
            b = json.loads(benchmark.read_text())
            group = b.get("group_id", group)
            function = "/".join(
                str(x) for x in (b.get("function_id"), b.get("value_str")) if x
            ) or function
        if group not in owners:
            skipped.add(group)
            continue
        mean = json.loads(estimates.read_text())["mean"]
        ci = mean["confidence_interval"]
        when = datetime.datetime.fromtimestamp(estimates.stat().st_mtime, datetime.timezone.utc)
        rows.append((group, function, mean["point_estimate"], ci["lower_bound"],
                     ci["upper_bound"], when))
    for group in sorted(skipped):
        print(f"perf_table: {group}: not declared by crates/magcal-core/benches, left out",
              file=sys.stderr)
    return rows


def machine_text():
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def table(rows, machine, owners):
    measured = measurements_of_sources()
    lines = [
        BEGIN,
        "<!-- written by tools/perf_table.py from target/criterion; edit that, not this -->",
        "",
        f"Criterion means (95 % interval) on {machine}, bench runs of "
        f"{min(r[5] for r in rows):%Y-%m-%d %H:%M}–{max(r[5] for r in rows):%H:%M} UTC.",
        "",
        "| bench file | group | function | measured | mean | 95 % interval |",
        "|---|---|---|---|---|---|",
    ]
    for group, function, mean, low, high, _ in sorted(
        rows, key=lambda r: (owners.get(r[0], "~"), r[0], r[1])
    ):
        source = owners.get(group, "?")
        lines.append(
            f"| `{source}` | {group} | {function} | {measured.get(source, '?')} | **{human(mean)}** | "
            f"{human(low)} – {human(high)} |"
        )
    lines.append(END)
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", help="cargo's target directory (default: CARGO_TARGET_DIR or target)")
    parser.add_argument("--readme", default=str(ROOT / "README.md"))
    parser.add_argument("--machine", help="the machine the figures were taken on")
    parser.add_argument("--check", action="store_true", help="only check that the table is current")
    args = parser.parse_args()
    target = Path(args.target or os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    criterion = target / "criterion"
    if not criterion.is_dir():
        fail(f"{criterion}: no criterion output; run `cargo bench -p magcal-core` first")
    owners = groups_of_sources()
    rows = read_benches(criterion, owners)
    if not rows:
        fail(f"{criterion}: no */*/new/estimates.json; run `cargo bench -p magcal-core` first")
    readme = Path(args.readme)
    text = readme.read_text(encoding="utf-8")
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        fail(f"{readme}: needs one `{BEGIN}` line and one `{END}` line after it")
    before, rest = text.split(BEGIN, 1)
    old, after = rest.split(END, 1)
    machine = args.machine
    if machine is None:
        found = re.search(r"Criterion means \(95 % interval\) on (.+?), bench runs of", old)
        machine = found.group(1) if found and args.check else machine_text()
    new_text = before + table(rows, machine, owners) + after
    if args.check:
        if new_text != text:
            fail(f"{readme}: the performance table is not the one criterion's output gives")
        return
    readme.write_text(new_text, encoding="utf-8")
    print(f"perf_table: {len(rows)} benches written to {readme}", file=sys.stderr)


if __name__ == "__main__":
    main()
