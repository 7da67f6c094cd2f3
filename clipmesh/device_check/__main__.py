"""``python -m clipmesh.device_check [--dry-run] [--out DIR]``: run the check, print a summary.

The report (every figure, JSON) is written to ``DIR/device_check.json`` after each step; the
table printed at the end holds the headline figures and the goals of issue 13 (paper preset at
most 40 ms per iteration and 8 GB, our rasterizer within 2x of nvdiffrast per primitive). Exit
status 0 when no step failed (skipped steps do not fail the check).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .steps import DEVICE_RUN, DRY_RUN, REPORT_NAME, STEPS, run_all, write_report

#: Issue 13's goals for the paper preset on an H100 and for our rasterizer.
PAPER_MS_GOAL = 40.0
PAPER_MEMORY_GB_GOAL = 8.0
RASTER_RATIO_GOAL = 2.0


def headline(name: str, result: dict) -> str:
    """The one line of figures the summary shows for a step's result."""
    if name == "environment":
        return f"{result.get('gpu', result['machine'])}, torch {result['torch']}"
    if name == "equivalence":
        rows = result["rows"]
        worst = max(rows, key=lambda r: _share(r["error"], r["tolerance"]))
        closest = f"{worst['check']} {worst['quantity']} {worst['error']:.3g}"
        return (
            f"{sum(r['passed'] for r in rows)}/{len(rows)} within tolerance; closest: "
            f"{closest} (tolerance {worst['tolerance']:g})"
        )
    if name == "cuda_tests":
        return ", ".join(f"{n} {k}" for k, n in result["counts"].items()) or "none collected"
    if name == "iteration":
        parts = []
        for case, r in result.items():
            text = f"{case} {r['iteration_ms']} ms (CLIP share {r['clip_share']})"
            if "peak_mem_mb" in r:
                text += f", {r['peak_mem_mb'] / 1024:.2f} GB"
            parts.append(text)
        return "; ".join(parts)
    if name == "raster":
        return "; ".join(f"{case} {r['render_ms']} ms" for case, r in result.items())
    if name == "versus_nvdiffrast":
        return ", ".join(f"{r['primitive']} x{r['ratio']}" for r in result["primitives"])
    if name == "subdivision":
        level2 = next((r for r in result["results"] if r["level"] == 2), result["results"][-1])
        return f"level {level2['level']} apply+backward {level2['apply_backward_ms']} ms"
    if name == "prior":
        return f"full {result['full_s']} s, DDIM {result['ddim_s']} s"
    if name == "clip_precision":
        return ", ".join(
            f"{dtype} gradient cos {r['gradient_cos_min']}" if "error" not in r else f"{dtype} -"
            for dtype, r in result["precisions"].items()
        )
    if name == "host_syncs":
        text = f"{result['sync_points']['per_call']} sync points per iteration"
        if "cuda_debug_mode" in result:
            text += f", {result['cuda_debug_mode']['per_iteration']} CUDA syncs"
        return text
    if name == "nondeterministic_ops":
        ops = result["ops"]
        return f"{len(ops)} kinds" + (f", most met: {next(iter(ops))}" if ops else "")
    return ""


def goals(report: dict) -> dict[str, bool | None]:
    """Issue 13's goals against the report's figures; None where a figure is missing."""
    steps = report["steps"]
    paper = steps.get("iteration", {}).get("result", {}).get("paper")
    versus = steps.get("versus_nvdiffrast", {}).get("result")
    out: dict[str, bool | None] = {
        f"paper preset <= {PAPER_MS_GOAL:g} ms/iteration": None,
        f"paper preset <= {PAPER_MEMORY_GB_GOAL:g} GB": None,
        f"rasterizer within {RASTER_RATIO_GOAL:g}x of nvdiffrast": None,
    }
    if paper and not report["plan"]["dry_run"]:
        keys = list(out)
        out[keys[0]] = paper["iteration_ms"] <= PAPER_MS_GOAL
        if "peak_mem_mb" in paper:
            out[keys[1]] = paper["peak_mem_mb"] / 1024 <= PAPER_MEMORY_GB_GOAL
    if versus and not report["plan"]["dry_run"]:
        out[list(out)[2]] = all(r["ratio"] <= RASTER_RATIO_GOAL for r in versus["primitives"])
    return out


def summary(report: dict) -> str:
    """The table printed at the end of a check."""
    lines = [f"{'step':<22} {'status':<8} {'s':>6}  figures"]
    for name, entry in report["steps"].items():
        if entry["status"] == "ok":
            try:
                text = headline(name, entry["result"])
            except (KeyError, TypeError, ValueError, StopIteration) as error:
                text = f"(no headline: {type(error).__name__} {error})"
        else:
            text = entry.get("error") or entry.get("reason", "")
        lines.append(f"{name:<22} {entry['status']:<8} {entry['seconds']:>6.1f}  {text}")
    for goal, met in goals(report).items():
        lines.append(f"goal: {goal}: {'-' if met is None else 'met' if met else 'NOT met'}")
    return "\n".join(lines)


def _share(error: float, tolerance: float) -> float:
    return error / tolerance if tolerance else float("inf")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clipmesh.device_check", description=__doc__)
    parser.add_argument("--dry-run", action="store_true", help="tiny sizes on the CPU")
    parser.add_argument("--out", type=Path, default=Path("out/device-check"))
    parser.add_argument("--only", nargs="+", choices=list(STEPS), help="run just these steps")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    plan = DRY_RUN if args.dry_run else DEVICE_RUN
    report = run_all(plan, args.out, args.only)
    report["goals"] = goals(report)
    write_report(args.out / REPORT_NAME, report)
    sys.stdout.write(summary(report) + "\n")
    sys.stdout.write(f"report: {args.out / REPORT_NAME}\n")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
