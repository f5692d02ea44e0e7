"""The claims table of the reduced-scale reproduction (docs/reproduction.md), from a runs folder or an export.

    python experiments/reproduction/claims.py experiments/reproduction/runs --seeds 2 3 4
    python experiments/reproduction/claims.py docs/reproduction/runs.json --seeds 2 3 4 --out claims.md
    python experiments/reproduction/claims.py /scratch/$USER/paper       # paper scale: one table per body, drift

A cell is a script at one severity and, for the consolidation scripts, one K (--num-consolidation-variables), in
one (env id, drift): so the same claims read the reduced grid here and the paper's grids.

The measure of a run is its evaluation return averaged over the run's evaluations (the paper's "average return";
the AUC over equally spaced evaluations orders runs the same way); a cell's value is the mean over its seeds with
a 95 % Student-t interval, mean +- t(0.975, n - 1) s / sqrt(n). A comparison "A > B" is held when A's interval lies
above B's, not held when it lies below, and inconclusive when they overlap; "A >= B" (as good or better) is not
held only when A's interval lies below B's, and held only when above. A claim is held when every comparison is
held, not held when any is not, inconclusive otherwise. Claim (e) compares, per seed, the attention on the four
fastest recalled variables (u_2..u_5) with that on the four slowest (u_6..u_9), over the whole run.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import plot  # noqa: E402

SEVERE, MILD = "severe", "mild"
# (claim, the paper's statement, [(A, op, B)]); a cell is (script, severity, K or None)
CLAIMS = [
    ("a", "stability beats plasticity under gradual drift: TD3+EWC and TD3+SC above TD3+CBP and TD3+P-last "
          "(Sec. 5.1, Fig. 1)",
     [(("td3_ewc", SEVERE, None), ">", ("td3_cbp", SEVERE, None)),
      (("td3_ewc", SEVERE, None), ">", ("td3_plast", SEVERE, None)),
      (("td3_sc", SEVERE, 9), ">", ("td3_cbp", SEVERE, None)),
      (("td3_sc", SEVERE, 9), ">", ("td3_plast", SEVERE, None))]),
    ("b", "SC beats EWC: TD3+SC > TD3+EWC, SF+SC > SF+EWC (Sec. 5.1-5.2, Figs. 1, 4)",
     [(("td3_sc", SEVERE, 9), ">", ("td3_ewc", SEVERE, None)),
      (("sf_sc", SEVERE, 9), ">", ("sf_ewc", SEVERE, None))]),
    ("c", "consolidating SFs beats consolidating Q-values under severe drift, SF+SC > TD3+SC > TD3; under mild "
          "drift SC on Q-values is as good or better (Sec. 5.2, Figs. 4-5, Appendix)",
     [(("sf_sc", SEVERE, 9), ">", ("td3_sc", SEVERE, 9)),
      (("td3_sc", SEVERE, 9), ">", ("td3", SEVERE, None)),
      (("td3_sc", MILD, 9), ">=", ("sf_sc", MILD, 9))]),
    ("d", "more consolidation variables help: K = 6 and 9 above K = 3 (Sec. 5.3)",
     [(("sf_sc", SEVERE, 6), ">", ("sf_sc", SEVERE, 3)),
      (("sf_sc", SEVERE, 9), ">", ("sf_sc", SEVERE, 3))]),
]
ATTENTION_CLAIM = ("e", "cross-attention attends more to the faster variables (Sec. 5.3, Fig. 7, Appendix O)",
                   ("sf_sc_xattn", SEVERE, 9))
CELLS = {c for _, _, comparisons in CLAIMS for a, _, b in comparisons for c in (a, b)} | {ATTENTION_CLAIM[2]}
FAST, SLOW = ("u2", "u3", "u4", "u5"), ("u6", "u7", "u8", "u9")
NAMES = {"td3": "TD3", "td3_ewc": "TD3+EWC", "td3_cbp": "TD3+CBP", "td3_plast": "TD3+P-last", "td3_sc": "TD3+SC",
         "sf": "SF", "sf_ewc": "SF+EWC", "sf_sc": "SF+SC", "sf_sc_xattn": "SF+SC+xattn"}


def t_ci(values, confidence=0.95):
    """(mean, low, high): the mean and its Student-t interval; one value: no interval (low = high = the value)."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float(x.mean()), float(x.mean()), float(x.mean())
    from scipy.stats import t

    half = t.ppf(0.5 + confidence / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return float(x.mean()), float(x.mean() - half), float(x.mean() + half)


def compare(a, b):
    """The verdict of "a > b" (or "a >= b") for two (mean, low, high) intervals: "held" (a's interval wholly above
    b's), "not held" (wholly below) or "inconclusive" (they overlap)."""
    if a[1] > b[2]:
        return "held"
    if a[2] < b[1]:
        return "not held"
    return "inconclusive"


def combine(verdicts):
    """A claim's verdict from its comparisons'; "pending" while any cell has fewer than 2 seeds."""
    if "pending" in verdicts:
        return "pending"
    if "not held" in verdicts:
        return "not held"
    return "held" if all(v == "held" for v in verdicts) else "inconclusive"


def run_measure(run):
    return float(np.mean(run["summary"]["eval_returns"]))


def fast_minus_slow(run):
    """Mean over the run's logged updates of attention on u_2..u_5 minus attention on u_6..u_9 (None: no data)."""
    series = plot.attention_series(run)
    if not all(k in series for k in FAST + SLOW):
        return None
    share = {k: np.mean([v for _, v in series[k]]) for k in FAST + SLOW}
    return float(sum(share[k] for k in FAST) - sum(share[k] for k in SLOW))


def experiments(runs, seeds):
    """{(env id, drift): {(script, severity, K or None): [finished runs at these seeds]}}."""
    out = {}
    for run in runs:
        if run["summary"].get("status") == "ok" and (not seeds or run["seed"] in seeds):
            cell = (run["script"], run["severity"], run["args"].get("num_consolidation_variables"))
            out.setdefault((run["env_id"], run["drift"]), {}).setdefault(cell, []).append(run)
    return dict(sorted(out.items()))


def label(cell):
    script, severity, k = cell
    return f"{NAMES.get(script, script)} ({severity}{'' if k is None else f', K = {k}'})"


def fmt(interval, n, digits=1):
    mean, low, high = interval
    return (f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}] (n = {n})" if n > 1
            else f"{mean:.{digits}f} (n = {n})")


def claims(by_cell):
    """[(claim, statement, [comparison lines], verdict)] for one experiment's {cell: runs}."""
    rows = []
    for claim, statement, comparisons in CLAIMS:
        lines, verdicts = [], []
        for a, op, b in comparisons:
            ra, rb = by_cell.get(a, []), by_cell.get(b, [])
            if len(ra) < 2 or len(rb) < 2:
                verdicts.append("pending")
                lines.append(f"{label(a)} {op} {label(b)}: {len(ra)} and {len(rb)} seeds so far")
                continue
            ia, ib = t_ci(list(map(run_measure, ra))), t_ci(list(map(run_measure, rb)))
            verdicts.append(verdict := compare(ia, ib))
            note = " (overlap: consistent with as good)" if op == ">=" and verdict == "inconclusive" else ""
            lines.append(f"{label(a)} {fmt(ia, len(ra))} {op} {label(b)} {fmt(ib, len(rb))}: {verdict}{note}")
        rows.append((claim, statement, lines, combine(verdicts)))
    claim, statement, cell = ATTENTION_CLAIM
    seeds = {r["seed"]: d for r in sorted(by_cell.get(cell, []), key=lambda r: r["seed"])
             if (d := fast_minus_slow(r)) is not None}
    if len(seeds) < 2:
        rows.append((claim, statement, [f"{label(cell)}: {len(seeds)} seeds with attention so far"], "pending"))
    else:
        interval = t_ci(list(seeds.values()))
        verdict = compare(interval, (0.0, 0.0, 0.0))
        each = ", ".join(f"{seed}: {d:.3f}" for seed, d in seeds.items())
        rows.append((claim, statement, [f"{label(cell)}, attention on u2..u5 minus on u6..u9 (uniform: 0): "
                                        f"{fmt(interval, len(seeds), digits=3)} (each seed: {each}): {verdict}"],
                     verdict))
    return rows


def markdown(rows, by_cell):
    lines = ["| claim | the paper | measured here: mean evaluation return over the run, 95 % t interval | verdict |",
             "| --- | --- | --- | --- |"]
    for claim, statement, measured, verdict in rows:
        lines.append(f"| ({claim}) | {statement} | {'<br>'.join(measured)} | **{verdict}** |")
    lines += ["", "| cell | mean evaluation return | each seed's (seed: value) | last evaluation | AUC / 1e6 |",
              "| --- | --- | --- | --- | --- |"]
    for cell, rs in sorted(by_cell.items(), key=lambda kv: (kv[0][1] != SEVERE, label(kv[0]))):
        rs, n = sorted(rs, key=lambda r: r["seed"]), len(rs)
        measures = [run_measure(r) for r in rs]
        last = t_ci([r["summary"]["eval_returns"][-1] for r in rs])
        auc = t_ci([r["summary"]["auc"] / 1e6 for r in rs])
        each = ", ".join(f"{r['seed']}: {m:.1f}" for r, m in zip(rs, measures))
        lines.append(f"| {label(cell)} | {fmt(t_ci(measures), n)} | {each} | {fmt(last, n)} | {fmt(auc, n)} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", help="a runs folder (the sweep's --runs-dir) or a file written by plot.py --export")
    p.add_argument("--seeds", nargs="+", type=int, help="the seeds that count (default: all)")
    p.add_argument("--out", help="write the tables into this markdown file (default: print them)")
    args = p.parse_args(argv)
    if not Path(args.runs).exists():
        print(f"error: no such folder or file: {args.runs}", file=sys.stderr)
        return 2
    exps = {key: by_cell for key, by_cell in experiments(plot.load_runs(args.runs), set(args.seeds or ())).items()
            if CELLS & set(by_cell)}  # e.g. four rooms (the DQN scripts) left out
    if not exps:
        print(f"error: no finished run of a claim's cell under {args.runs}", file=sys.stderr)
        return 2
    text = "\n".join(f"### {env_id}, drift {drift}\n\n{markdown(claims(by_cell), by_cell)}"
                     for (env_id, drift), by_cell in exps.items())
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
