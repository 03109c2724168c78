"""Rows of one or more experiment directories against a reference row: per-seed values, two-sided
Welch and permutation tests, Holm over the compared rows (``shwm_jax.analysis.stats``).

    python benchmarks/compare_rows.py --against results/minigrid-memory-s8-1.28m-grid-frame:ppo-mlp \
        --rows results/minigrid-memory-s8-1.28m-grid-frame:ppo-gru \
               results/minigrid-memory-s8-1.28m-grid-frame:shwm-nm \
               results/minigrid-memory-s8-1.28m-grid-frame:no-map \
               results/minigrid-memory-s8-1.28m-grid-frame:no-bonus \
               results/minigrid-memory-s8-1.28m-grid-frame:no-map@eta=0 \
        --out benchmarks/results/minigrid_memory_s8_compare.json

``experiments``' report compares every row with ``shwm-nm`` inside one directory; this compares
rows across directories that share env, seeds and budget (the script checks the env and the
seeds; the budget is the caller's claim) with any reference row, for the greedy (``eval``) and
sampled (``eval_sampled``) evaluations.  Prints a markdown table and, with ``--out``, writes the
numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shwm_jax.analysis import report, stats

BLOCKS = ("eval", "eval_sampled")


def _spec(text: str) -> tuple[str, str]:
    d, sep, row = text.rpartition(":")
    if not sep or not d or not row:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected DIR:ROW, e.g. results/gridnav-rooms-13x13-3.84m:ppo-mlp"
        )
    return d, row


def _load(spec, runs, metric, block):
    d, row = spec
    if d not in runs:
        runs[d] = report.load_run(d)
    vals = report.values(runs[d], row, metric, block)
    if vals is None:
        sys.exit(f"error: {d} has no row {row!r} with {block}.{metric}")
    return vals


def _seeds(spec, runs) -> list:
    d, row = spec
    return [p.get("seed") for p in report._per_seed(runs[d], row) or []]


def compare(against, rows, metric="success_rate"):
    runs: dict = {}
    out = {"against": ":".join(against), "metric": metric, "blocks": {}}
    _load(against, runs, metric, "eval")
    env = runs[against[0]]["experiment"].get("env")
    for r in rows:
        _load(r, runs, metric, "eval")
        if runs[r[0]]["experiment"].get("env") != env:
            sys.exit(f"error: {r[0]} is on {runs[r[0]]['experiment'].get('env')}, {against[0]} on {env}")
        if _seeds(r, runs) != _seeds(against, runs):
            sys.exit(
                f"error: {':'.join(r)} has seeds {_seeds(r, runs)}, {':'.join(against)} "
                f"{_seeds(against, runs)}; compare rows of the same seeds"
            )
    for block in BLOCKS:
        ref = _load(against, runs, metric, block)
        vals = [_load(r, runs, metric, block) for r in rows]
        welch = [stats.welch_t_test(v, ref) for v in vals]
        perm = [stats.permutation_test(v, ref) for v in vals]
        hw, hp = stats.holm(welch), stats.holm(perm)
        out["blocks"][block] = {
            "reference": {"mean": float(ref.mean()), "std": float(ref.std(ddof=1)), "n": len(ref)},
            "rows": [
                {
                    "row": ":".join(r), "mean": float(v.mean()), "std": float(v.std(ddof=1)),
                    "min": float(v.min()), "max": float(v.max()), "n": len(v),
                    "diff": float(v.mean() - ref.mean()), "welch_p": welch[i], "welch_holm": hw[i],
                    "perm_p": perm[i], "perm_holm": hp[i],
                }
                for i, (r, v) in enumerate(zip(rows, vals, strict=True))
            ],
        }  # fmt: skip
    return out


def markdown(result) -> str:
    lines = []
    for block, b in result["blocks"].items():
        ref = b["reference"]
        lines.append(f"{block}: {result['against']} {ref['mean']:.4g} ± {ref['std']:.2g} (n = {ref['n']})\n")
        lines.append("| row | mean ± std | min–max | diff | Welch p (Holm) | permutation p (Holm) |")
        lines.append("|---|---|---|---:|---|---|")
        for r in b["rows"]:
            lines.append(
                f"| {r['row']} | {r['mean']:.4g} ± {r['std']:.2g} | {r['min']:.3g}–{r['max']:.3g} | "
                f"{r['diff']:+.3g} | {r['welch_p']:.2g} ({r['welch_holm']:.2g}) | "
                f"{r['perm_p']:.2g} ({r['perm_holm']:.2g}) |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", type=_spec, required=True, help="DIR:ROW, the reference row")
    ap.add_argument("--rows", type=_spec, nargs="+", required=True, help="DIR:ROW ... to compare with it")
    ap.add_argument("--metric", default="success_rate", help="a per-seed metric (default: success_rate)")
    ap.add_argument("--out", type=Path, help="also write the numbers here as JSON")
    args = ap.parse_args(argv)
    result = compare(args.against, args.rows, args.metric)
    print(markdown(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
