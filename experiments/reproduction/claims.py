"""The claims table of the reduced-scale reproduction (docs/reproduction.md), from a runs folder or an export.

    python experiments/reproduction/claims.py docs/reproduction/runs.json --seeds 2 3 4 5 6
    python experiments/reproduction/claims.py docs/reproduction/runs.json --seeds 2 3 4 5 6 --out claims.md \
        --figures docs/reproduction
    python experiments/reproduction/claims.py /scratch/$USER/paper       # paper scale: one table per body, drift

A cell is a script at one severity and, for the consolidation scripts, one K (--num-consolidation-variables) and
one chain (--chain), in one (env id, drift, env steps a run): so the same claims read the reduced grid here and the
paper's grids, and a pilot or a length probe in the same runs folder is a table of its own.

The measure of a run is its evaluation return averaged over the run's evaluations (the paper's "average return";
the AUC over equally spaced evaluations orders runs the same way). A seed drives the same drift path in every
script, so the seeds pair the runs of two cells: a comparison "A > B" is decided on the per-seed differences
A_s - B_s (the seeds both cells ran) with a 95 % Student-t interval, mean +- t(0.975, n - 1) s / sqrt(n): held
when the interval lies above 0, not held when below, inconclusive otherwise. "A >= B" (as good or better) reads
the same interval; inside it 0 is reported as "consistent with as good". A claim is held when every comparison
is held, not held when any is not, inconclusive otherwise. Beside it, unpaired: each cell's own t interval, held
only where the two intervals do not overlap (the first reproduction's rule). Claim (e) compares, per seed, the
attention on the four fastest recalled variables (u_2..u_5) with that on the four slowest (u_6..u_9), over the
run. The chain row asks the same of the authors' chain against the paper text's (`--chain paper`).
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import plot  # noqa: E402

SEVERE, MILD, AUTHORS, PAPER = "severe", "mild", "authors", "paper"


def cell(script, severity=SEVERE, k=None, chain=AUTHORS):
    """(script, severity, K, chain); K and chain only for the consolidation scripts (K 9 unless given)."""
    return (script, severity, k or 9, chain) if "_sc" in script else (script, severity, None, None)


TD3, TD3_SC, TD3_EWC, TD3_CBP, TD3_PLAST = (cell(s) for s in ("td3", "td3_sc", "td3_ewc", "td3_cbp", "td3_plast"))
SF, SF_EWC, SF_SC = cell("sf"), cell("sf_ewc"), cell("sf_sc")
# (claim, the paper's statement, [(A, op, B)])
CLAIMS = [
    ("a", "stability beats plasticity under gradual drift: TD3+EWC and TD3+SC above TD3+CBP and TD3+P-last "
          "(Sec. 5.1, Fig. 1)",
     [(TD3_EWC, ">", TD3_CBP), (TD3_EWC, ">", TD3_PLAST), (TD3_SC, ">", TD3_CBP), (TD3_SC, ">", TD3_PLAST)]),
    ("b", "SC beats EWC: TD3+SC > TD3+EWC, SF+SC > SF+EWC (Secs. 5.1-5.2, Figs. 1, 4)",
     [(TD3_SC, ">", TD3_EWC), (SF_SC, ">", SF_EWC)]),
    ("c", "consolidating SFs beats consolidating Q-values under severe drift, SF+SC > TD3+SC > TD3; under mild "
          "drift SC on Q-values is as good or better (Sec. 5.2, Figs. 4-5, Appendix)",
     [(SF_SC, ">", TD3_SC), (TD3_SC, ">", TD3), (cell("td3_sc", MILD), ">=", cell("sf_sc", MILD))]),
    ("d", "more consolidation variables (6-9) help; zero variables is SF: K = 6 and 9 above K = 3 and above "
          "K = 0 (Sec. 5.3, Fig. 6)",
     [(cell("sf_sc", k=6), ">", cell("sf_sc", k=3)), (SF_SC, ">", cell("sf_sc", k=3)),
      (cell("sf_sc", k=6), ">", SF), (SF_SC, ">", SF)]),
]
ATTENTION_CLAIM = ("e", "cross-attention attends more to the faster variables (Sec. 5.3, Fig. 7, Appendix O)",
                   cell("sf_sc_xattn"))
CHAIN_ROW = ("chain", "not a claim of the paper: the authors' chain (the scripts' default) above the paper text's "
                      "(Appendix B, `--chain paper`)",
             [(TD3_SC, ">", cell("td3_sc", chain=PAPER)), (SF_SC, ">", cell("sf_sc", chain=PAPER))])
ROWS = CLAIMS + [CHAIN_ROW]
CELLS = ({c for _, _, comparisons in ROWS for a, _, b in comparisons for c in (a, b)} | {ATTENTION_CLAIM[2]})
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
    """The unpaired verdict of "a > b" for two (mean, low, high) intervals: "held" (a's interval wholly above b's),
    "not held" (wholly below) or "inconclusive" (they overlap)."""
    if a[1] > b[2]:
        return "held"
    if a[2] < b[1]:
        return "not held"
    return "inconclusive"


def paired_verdict(interval):
    """The verdict of "a > b" from the interval of the per-seed differences a - b: above 0 held, below not held."""
    return compare(interval, (0.0, 0.0, 0.0))


def combine(verdicts):
    """A claim's verdict from its comparisons': not held when any is, whatever the others; else "pending" while any
    comparison lacks seeds (a cut cell's stays so)."""
    if "not held" in verdicts:
        return "not held"
    if "pending" in verdicts:
        return "pending"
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


def run_cell(run):
    """A run's cell (plot.consolidation_chain: a run saved before --chain existed ran the paper chain)."""
    k = run["args"].get("num_consolidation_variables")
    return (run["script"], run["severity"], k, None if k is None else plot.consolidation_chain(run))


def experiments(runs, seeds):
    """{(env id, drift, env steps a run): {cell: [finished runs at these seeds]}}: runs of other lengths (a pilot, a
    length probe) are experiments of their own."""
    out = {}
    for run in runs:
        if run["summary"].get("status") == "ok" and (not seeds or run["seed"] in seeds):
            key = (run["env_id"], run["drift"], run["args"].get("total_timesteps"))
            out.setdefault(key, {}).setdefault(run_cell(run), []).append(run)
    for (env_id, drift, _), by_cell in out.items():  # a cell is one flag set, and a seed counts once (plot.py's rule)
        for cell, rs in by_cell.items():
            flags = plot.differing_flags(rs)
            if flags:
                raise ValueError(f"{label(cell)} on {env_id}, drift {drift}: its runs differ in "
                                 f"{', '.join('--' + f.replace('_', '-') for f in flags)} "
                                 f"({', '.join(map(plot.run_id, rs))}); a cell is one flag set (plot.py draws "
                                 "them apart)")
            by_cell[cell] = plot.one_per_seed(rs, f"{label(cell)} on {env_id}, drift {drift}")
    return dict(sorted(out.items(), key=lambda kv: (kv[0][:2], kv[0][2] or 0)))


def label(cell):
    script, severity, k, chain = cell
    extra = "" if k is None else f", K = {k}" + ("" if chain == AUTHORS else f", {chain} chain")
    return f"{NAMES.get(script, script)} ({severity}{extra})"


def fmt(interval, n, digits=1):
    mean, low, high = interval
    return (f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}] (n = {n})" if n > 1
            else f"{mean:.{digits}f} (n = {n})")


def comparison(by_cell, a, op, b):
    """One comparison's numbers: the paired differences per seed with their interval and verdict, and the unpaired
    intervals of the two cells with theirs ("pending" under 2 seeds)."""
    ma = {r["seed"]: run_measure(r) for r in by_cell.get(a, [])}
    mb = {r["seed"]: run_measure(r) for r in by_cell.get(b, [])}
    seeds = sorted(ma.keys() & mb.keys())
    diffs = {s: ma[s] - mb[s] for s in seeds}
    out = dict(a=a, op=op, b=b, diffs=diffs, a_values=ma, b_values=mb, paired=None, paired_verdict="pending",
               a_interval=None, b_interval=None, unpaired_verdict="pending")
    if len(seeds) >= 2:
        out["paired"] = t_ci(list(diffs.values()))
        out["paired_verdict"] = paired_verdict(out["paired"])
    if len(ma) >= 2 and len(mb) >= 2:
        out["a_interval"], out["b_interval"] = t_ci(list(ma.values())), t_ci(list(mb.values()))
        out["unpaired_verdict"] = compare(out["a_interval"], out["b_interval"])
    return out


def claims(by_cell):
    """[dict(claim, statement, comparisons, verdict, unpaired_verdict)] for one experiment's {cell: runs}: the
    claims (a)-(d), the chain row, then (e)."""
    rows = []
    for claim, statement, comparisons in ROWS:
        comps = [comparison(by_cell, a, op, b) for a, op, b in comparisons]
        rows.append(dict(claim=claim, statement=statement, comparisons=comps,
                         verdict=combine([c["paired_verdict"] for c in comps]),
                         unpaired_verdict=combine([c["unpaired_verdict"] for c in comps])))
    claim, statement, xattn = ATTENTION_CLAIM
    seeds = {r["seed"]: d for r in sorted(by_cell.get(xattn, []), key=lambda r: r["seed"])
             if (d := fast_minus_slow(r)) is not None}
    interval = t_ci(list(seeds.values())) if len(seeds) >= 2 else None
    verdict = paired_verdict(interval) if interval else "pending"
    rows.append(dict(claim=claim, statement=statement, comparisons=[], attention=dict(cell=xattn, seeds=seeds,
                     interval=interval), verdict=verdict, unpaired_verdict=verdict))
    return rows


def comparison_text(c):
    name = f"{label(c['a'])} {c['op']} {label(c['b'])}"
    if c["paired"] is None:
        return name, f"{len(c['diffs'])} paired seeds so far", "pending"
    each = ", ".join(f"{s}: {d:+.1f}" for s, d in c["diffs"].items())
    note = " (consistent with as good)" if c["op"] == ">=" and c["paired_verdict"] == "inconclusive" else ""
    return name, f"{fmt(c['paired'], len(c['diffs']))} (each seed: {each})", c["paired_verdict"] + note


def markdown(rows, by_cell):
    lines = ["| claim | the paper | verdict (paired) | unpaired (intervals do not overlap) |",
             "| --- | --- | --- | --- |"]
    for row in rows:
        lines.append(f"| ({row['claim']}) | {row['statement']} | **{row['verdict']}** | {row['unpaired_verdict']} |")
    lines += ["", "| claim | comparison | paired: A - B per seed, 95 % t interval | paired verdict | "
              "unpaired: A, B, 95 % t intervals | unpaired verdict |", "| --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        for c in row["comparisons"]:
            name, paired, verdict = comparison_text(c)
            unpaired = ("-" if c["a_interval"] is None else
                        f"{fmt(c['a_interval'], len(c['a_values']))}; {fmt(c['b_interval'], len(c['b_values']))}")
            lines.append(f"| ({row['claim']}) | {name} | {paired} | {verdict} | {unpaired} | "
                         f"{c['unpaired_verdict']} |")
        if "attention" in row:
            att = row["attention"]
            each = ", ".join(f"{s}: {d:+.3f}" for s, d in att["seeds"].items())
            value = (f"{fmt(att['interval'], len(att['seeds']), digits=3)} (each seed: {each})" if att["interval"]
                     else f"{len(att['seeds'])} seeds with attention so far")
            lines.append(f"| ({row['claim']}) | {label(att['cell'])}: attention on u2..u5 minus on u6..u9 (uniform: "
                         f"0) | {value} | {row['verdict']} | - | - |")
    lines += ["", "| cell | mean evaluation return | each seed's (seed: value) | last evaluation | AUC / 1e6 | "
              "minutes a run (wall) |", "| --- | --- | --- | --- | --- | --- |"]
    walls = []  # the wall times (s) of the runs that record one
    for c in sorted(CELLS | set(by_cell), key=lambda c: (c[1] != SEVERE, label(c))):
        rs = sorted(by_cell.get(c, []), key=lambda r: r["seed"])
        if not rs:  # a claim's cell that did not run (cut, or not yet)
            lines.append(f"| {label(c)} | not run | - | - | - | - |")
            continue
        measures = [run_measure(r) for r in rs]
        last = t_ci([r["summary"]["eval_returns"][-1] for r in rs])
        auc = t_ci([r["summary"]["auc"] / 1e6 for r in rs])
        each = ", ".join(f"{r['seed']}: {m:.1f}" for r, m in zip(rs, measures))
        cell_walls = [r["summary"]["wall_time_s"] for r in rs if r["summary"].get("wall_time_s")]
        walls += cell_walls
        minutes = f"{np.mean(cell_walls) / 60:.0f}" if cell_walls else "-"
        lines.append(f"| {label(c)} | {fmt(t_ci(measures), len(rs))} | {each} | {fmt(last, len(rs))} | "
                     f"{fmt(auc, len(rs))} | {minutes} |")
    runs = sum(len(rs) for rs in by_cell.values())
    lines += ["", f"{runs} runs; {sum(walls) / 3600:.1f} core-hours by the wall times of the {len(walls)} that "
              "record one."]
    return "\n".join(lines) + "\n"


def short(cell):
    script, severity, k, chain = cell
    extra = ("" if k in (None, 9) else f" K{k}") + ("" if chain in (None, AUTHORS) else f", {chain} chain")
    return NAMES.get(script, script) + extra + ("" if severity == SEVERE else f" ({severity})")


def paired_panel(ax, comps, names, fontsize=8):
    """One row a comparison, top down: its per-seed differences (dots) and their mean with the 95 % t interval,
    green above 0, red below, blue across it; a line at 0."""
    for i, c in enumerate(comps):
        y = len(comps) - 1 - i
        ax.scatter(list(c["diffs"].values()), [y] * len(c["diffs"]), s=12, color="0.4", zorder=3)
        if c["paired"]:
            mean, low, high = c["paired"]
            color = {"held": "tab:green", "not held": "tab:red"}.get(c["paired_verdict"], "tab:blue")
            ax.errorbar([mean], [y], xerr=[[mean - low], [high - mean]], fmt="D", color=color, capsize=3, ms=5)
    ax.axvline(0, color="k", linewidth=0.8)
    ax.set_yticks(range(len(comps)), list(reversed(names)), fontsize=fontsize)


def write_out(text, out):
    """The tables into `out` (its folder made), or on stdout."""
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    else:
        print(text)


def make_figures(rows, by_cell, out, name):
    """claims_paired_{name}.png: per comparison, the per-seed differences (dots) and their mean with the 95 % t
    interval; claims_curves_{name}.png: one panel per comparison with the two cells' evaluation curves;
    claims_attention_{name}.png: (e)'s attention per variable over the run, per seed. Returns their data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    comps = [(row["claim"], c) for row in rows for c in row["comparisons"]]
    data = {}
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(comps) + 1.2))
    paired_panel(ax, [c for _, c in comps], [f"({claim}) {short(c['a'])} {c['op']} {short(c['b'])}"
                                            for claim, c in comps], fontsize=7)
    ax.set_xlabel("A - B, mean evaluation return over the run: per seed (dots),\nmean and 95 % t interval "
                  "(green: above 0, red: below 0, blue: neither)", fontsize=7)
    ax.set_title(", ".join(name.split("__")), fontsize=9)
    plot.save(fig, out / f"claims_paired_{name}.png")
    data[f"claims_paired_{name}.png"] = [dict(claim=claim, a=label(c["a"]), op=c["op"], b=label(c["b"]),
                                              diffs=c["diffs"], interval=c["paired"], verdict=c["paired_verdict"])
                                         for claim, c in comps]

    cols = 4
    nrows = max(1, -(-len(comps) // cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), squeeze=False)
    curves = {}
    for ax, (claim, c) in zip(axes.flat, comps):
        pair = {short(x): by_cell[x] for x in (c["a"], c["b"]) if by_cell.get(x)}
        d = plot.curves(pair)
        if d:
            plot.plot_curves(ax, d, "evaluation return", names=str)
        ax.set_title(f"({claim}) {short(c['a'])} {c['op']} {short(c['b'])}: {c['paired_verdict']}", fontsize=8)
        curves[f"({claim}) {label(c['a'])} {c['op']} {label(c['b'])}"] = d
    for ax in list(axes.flat)[len(comps):]:
        ax.axis("off")
    plot.save(fig, out / f"claims_curves_{name}.png")
    data[f"claims_curves_{name}.png"] = curves

    att_row = next(row for row in rows if "attention" in row)
    xattn = att_row["attention"]["cell"]
    per_seed = {r["seed"]: plot.attention_series(r) for r in sorted(by_cell.get(xattn, []), key=lambda r: r["seed"])}
    per_seed = {s: {k: float(np.mean([v for _, v in pts])) for k, pts in series.items()}
                for s, series in per_seed.items() if series}
    if per_seed:
        names = sorted({k for v in per_seed.values() for k in v}, key=lambda k: int(k[1:]))
        fig, ax = plt.subplots(figsize=(6, 4))
        means = [np.mean([v[k] for v in per_seed.values() if k in v]) for k in names]
        ax.bar(range(len(names)), means, color="0.8", label="mean over seeds")
        for s, v in per_seed.items():
            ax.plot(range(len(names)), [v.get(k, np.nan) for k in names], marker="o", ms=3, label=f"seed {s}")
        ax.axhline(1 / len(names), color="k", linewidth=0.8, linestyle="--", label="uniform")
        ax.set_xticks(range(len(names)), names)
        ax.set_xlabel("recalled variable (u_2 fastest)")
        ax.set_ylabel("attention probability, mean over the run")
        ax.legend(fontsize=7)
        ax.set_title(f"(e) {label(xattn)}: {att_row['verdict']}", fontsize=9)
        plot.save(fig, out / f"claims_attention_{name}.png")
        data[f"claims_attention_{name}.png"] = per_seed
    return data


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", help="a runs folder (the sweep's --runs-dir) or a file written by plot.py --export")
    p.add_argument("--seeds", nargs="+", type=int, help="the seeds that count (default: all)")
    p.add_argument("--out", help="write the tables into this markdown file (default: print them)")
    p.add_argument("--figures", metavar="DIR", help="also draw the claims' figures into DIR (and claims.json, the "
                   "numbers behind them)")
    args = p.parse_args(argv)
    if not Path(args.runs).exists():
        print(f"error: no such folder or file: {args.runs}", file=sys.stderr)
        return 2
    try:
        exps = {key: by_cell for key, by_cell in experiments(plot.load_runs(args.runs), set(args.seeds or ())).items()
                if CELLS & set(by_cell)}  # e.g. four rooms (the DQN scripts) left out
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not exps:
        print(f"error: no finished run of a claim's cell under {args.runs}", file=sys.stderr)
        return 2
    texts, numbers = [], {}
    for (env_id, drift, steps), by_cell in exps.items():
        rows = claims(by_cell)
        length = "" if len({key[2] for key in exps}) == 1 or steps is None else f", {steps:,} env steps a run"
        texts.append(f"### {env_id}, drift {drift}{length}\n\n{markdown(rows, by_cell)}")
        if args.figures:
            name = f"{env_id}__{drift}" + ("" if not length else f"__{steps}")
            numbers.update(make_figures(rows, by_cell, Path(args.figures), name))
    text = "\n".join(texts)
    if args.figures:
        (Path(args.figures) / "claims.json").write_text(json.dumps(numbers, indent=1, default=str))
    write_out(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
