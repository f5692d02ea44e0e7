"""The third reproduction's tables and figures (docs/reproduction_length.md), from its runs and take two's.

    python experiments/reproduction/length.py docs/reproduction_length/runs.json \
        --take-two docs/reproduction/runs.json --moves docs/reproduction_length/moves.json \
        --out docs/reproduction_length/results.md --figures docs/reproduction_length

A cell is a script and a flag set of experiments/reproduction/length.toml (`w64`: hidden / batch 64 at the paper's
schedule; `cpu_k5`: take two's protocol with K = 5; ...); take two's runs enter as the flag set `cpu` (its severe
cells), the cells block 5 is paired with. The measure of a run, the paired rule and the verdicts are take two's
(claims.py): per comparison "A > B" the per-seed differences of the mean evaluation return over the run, their
95 % t interval, held above 0, not held below. Beside them, Holm's step-down correction over every comparison that
ran (two-sided paired t tests); the gap of every SC cell to its base by drift cycle; the TD3 + SC - TD3 gap against
width with the diagnostic of experiments/reproduction/weight_moves.py beside it.
"""
import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent.parent), str(Path(__file__).resolve().parent)]
import claims  # noqa: E402
import plot  # noqa: E402

TAKE_TWO = "cpu"
WIDTHS = {"w64": 64, "w128": 128, "w256": 256}
# (block, A, ">", B), fixed on the page before the grid; a cell is (script, flag set)
COMPARISONS = [
    ("1", ("td3_sc", "w64"), ">", ("td3", "w64")),
    ("2", ("td3_sc", "w128"), ">", ("td3", "w128")),
    ("2", ("td3_sc", "w256"), ">", ("td3", "w256")),
    ("3", ("sf_sc", "w64"), ">", ("sf", "w64")),
    ("3", ("sf_sc", "w64"), ">", ("td3_sc", "w64")),
    ("3", ("sf_sc", "w128"), ">", ("sf", "w128")),
    ("3", ("sf_sc", "w128"), ">", ("td3_sc", "w128")),
    ("5", ("td3_sc", "cpu_shared_init"), ">", ("td3_sc", TAKE_TWO)),
    ("5", ("td3_sc", "cpu_k5"), ">", ("td3_sc", TAKE_TWO)),
    ("5", ("td3_sc", "cpu_shared_init"), ">", ("td3", TAKE_TWO)),
    ("5", ("td3_sc", "cpu_k5"), ">", ("td3", TAKE_TWO)),
    ("6 (a)", ("td3_ewc", "w64"), ">", ("td3_cbp", "w64")),
    ("6 (a)", ("td3_sc", "w64"), ">", ("td3_cbp", "w64")),
    ("6 (b)", ("td3_sc", "w64"), ">", ("td3_ewc", "w64")),
    ("6 (d)", ("sf_sc", "w64_k6"), ">", ("sf_sc", "w64_k3")),
    ("6 (d)", ("sf_sc", "w64"), ">", ("sf_sc", "w64_k3")),
    ("6 (d)", ("sf_sc", "w64_k6"), ">", ("sf", "w64")),
    ("6 chain", ("td3_sc", "w64"), ">", ("td3_sc", "w64_paper_chain")),
    ("6 chain", ("sf_sc", "w64"), ">", ("sf_sc", "w64_paper_chain")),
]
ATTENTION = ("6 (e)", ("sf_sc_xattn", "w64"))  # attention on u_2..u_5 minus on u_6..u_9, per seed, against 0
NAMED = {c for _, a, _, b in COMPARISONS for c in (a, b)}
# cells the page's stop rule cut: "cut", not "pending". By its amendment of 2026-12-25 (a run must end within a
# sitting), and at the budget's end (20 h spent, sitting 9): what an extension of the budget would run, the rest of
# length_rest.toml (it keeps them; block 3's seed 6 at 64 / 64 is a seed of a cell that ran, not a cell)
CUT_SITTING = {("td3", "w256"), ("td3_sc", "w256")}
CUT_BUDGET = {("td3", "diag_w1024"), ("sf", "w128"), ("sf_sc", "w128"), ("td3_ewc", "w64"), ("td3_cbp", "w64"),
              ("sf_sc", "w64_k3"), ("sf_sc", "w64_k6"), ("td3_sc", "w64_paper_chain"), ("sf_sc", "w64_paper_chain"),
              ("sf_sc_xattn", "w64")}
CUT = CUT_SITTING | CUT_BUDGET


def base_of(cell):
    """The cell an SC cell runs on without the chain (its gap by drift cycle is against it); None for the others."""
    script, flag_set = cell
    if flag_set.startswith("diag") or "_sc" not in script:
        return None
    width = flag_set.split("_")[0]
    return ("td3" if script.startswith("td3") else "sf", TAKE_TWO if flag_set.startswith("cpu") else width)


SETS = {TAKE_TWO: "take two", "cpu_shared_init": "--no-independent-init, take two's protocol",
        "cpu_k5": "K = 5, take two's protocol", "w64_k3": "K = 3, 64 / 64", "w64_k6": "K = 6, 64 / 64",
        "w64_paper_chain": "paper chain, 64 / 64"}


def label(cell):
    script, flag_set = cell
    size = SETS.get(flag_set) or (f"{WIDTHS[flag_set]} / {WIDTHS[flag_set]}" if flag_set in WIDTHS else flag_set)
    return f"{claims.NAMES.get(script, script)} ({size})"


def cells(runs, take_two=(), seeds=()):
    """{cell: [runs, one a seed]}: this grid's finished runs and take two's severe runs of the cells compared here
    (its TD3 and TD3 + SC, flag set `cpu`), at these seeds."""
    out = {}
    theirs = [r for r in take_two if (r["script"], r["flag_set"]) in NAMED and r["severity"] == "severe"]
    for run in list(runs) + theirs:
        if run["summary"].get("status") == "ok" and (not seeds or run["seed"] in seeds):
            out.setdefault((run["script"], run["flag_set"]), []).append(run)
    return {c: plot.one_per_seed(rs, label(c)) for c, rs in sorted(out.items())}


def paired_p(diffs):
    """Two-sided p-value of the paired t test of mean(diffs) = 0 (n >= 2; all differences equal: 0 or 1)."""
    from scipy.stats import t

    x = np.asarray(diffs, dtype=float)
    sd = x.std(ddof=1)
    if sd == 0:
        return 1.0 if x.mean() == 0 else 0.0
    return float(2 * t.sf(abs(x.mean()) / (sd / math.sqrt(len(x))), len(x) - 1))


def holm(pvalues):
    """Holm's step-down adjusted p-values, in the input's order: the i-th smallest p times (m - i + 1), made
    non-decreasing along the ranks and capped at 1."""
    order = sorted(range(len(pvalues)), key=lambda i: pvalues[i])
    adjusted, running = [0.0] * len(pvalues), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(pvalues) - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def holm_verdict(mean, adjusted, alpha=0.05):
    return "inconclusive" if adjusted >= alpha else "held" if mean > 0 else "not held"


def comparisons(by_cell):
    """Every comparison with its paired numbers (claims.comparison), its p-value and, over those that ran, Holm's."""
    rows = []
    for block, a, op, b in COMPARISONS:
        c = claims.comparison(by_cell, a, op, b)
        c.update(block=block, p=paired_p(list(c["diffs"].values())) if c["paired"] else None)
        rows.append(c)
    block, cell = ATTENTION
    seeds = {r["seed"]: d for r in sorted(by_cell.get(cell, []), key=lambda r: r["seed"])
             if (d := claims.fast_minus_slow(r)) is not None}
    interval = claims.t_ci(list(seeds.values())) if len(seeds) >= 2 else None
    rows.append(dict(block=block, a=cell, op="attends more to the faster than to the slower variables", b=None,
                     diffs=seeds, paired=interval, paired_verdict=claims.paired_verdict(interval) if interval
                     else "pending", p=paired_p(list(seeds.values())) if interval else None))
    for r in rows:  # not run, and a side of it cut by the stop rule (the attention row: its one cell)
        if r["paired"] is None and {r["a"], r["b"]} & CUT:
            r["paired_verdict"] = r["holm_verdict"] = "cut"
    ran = [r for r in rows if r["p"] is not None]
    for r, adjusted in zip(ran, holm([r["p"] for r in ran])):
        r.update(holm=adjusted, holm_verdict=holm_verdict(r["paired"][0], adjusted))
    for r in rows:
        r.setdefault("holm", None), r.setdefault("holm_verdict", "pending")
    return rows


def shared_facts(rows):
    """Lines naming each cell that is a side of two or more decided (held / not held) comparisons."""
    sides = {}
    for r in rows:
        if r["paired_verdict"] in ("held", "not held"):
            for cell in (r["a"], r["b"]):
                if cell is not None:
                    sides.setdefault(cell, []).append(r)
    return [f"{label(cell)} is a side of {len(rs)} decided comparisons ("
            + "; ".join(f"{name(r)}: {r['paired_verdict']}" for r in rs) + "): they rest on its runs together."
            for cell, rs in sorted(sides.items(), key=lambda kv: -len(kv[1])) if len(rs) >= 2]


def name(r):
    return f"{label(r['a'])} {r['op']}" + (f" {label(r['b'])}" if r["b"] else "")


def cycles(run):
    """[(first step, last step)] of the drift cycles its evaluations fall in (period: the run's --drift-period)."""
    period = run["args"].get("drift_period") or 250_000
    steps = run["summary"]["eval_steps"]
    return [(c * period + 1, (c + 1) * period) for c in range(math.ceil(max(steps) / period))]


def per_cycle(run):
    """The mean evaluation return within each drift cycle."""
    steps, returns = np.asarray(run["summary"]["eval_steps"]), np.asarray(run["summary"]["eval_returns"], float)
    return [float(returns[(steps >= lo) & (steps <= hi)].mean()) for lo, hi in cycles(run)]


def gaps_by_cycle(by_cell):
    """{SC cell: dict(base, seeds, cycles: [dict(gap=(mean, low, high), ratio, n)])}: per seed the mean difference
    of the evaluations in each cycle (the two runs share their evaluation steps), then over the seeds."""
    out = {}
    for cell in by_cell:
        base = base_of(cell)
        if base is None or not by_cell.get(base):
            continue
        a = {r["seed"]: per_cycle(r) for r in by_cell[cell]}
        b = {r["seed"]: per_cycle(r) for r in by_cell[base]}
        seeds = sorted(a.keys() & b.keys())
        if not seeds:
            continue
        n = min(len(a[s]) for s in seeds)
        rows = []
        for c in range(n):
            d = [a[s][c] - b[s][c] for s in seeds]
            rows.append(dict(gap=claims.t_ci(d), n=len(d), each=dict(zip(seeds, d)),
                             ratio=float(np.mean([a[s][c] for s in seeds]) / np.mean([b[s][c] for s in seeds]))))
        out[cell] = dict(base=base, seeds=seeds, cycles=rows)
    return out


def critic_moves(moves, script="td3"):
    """{(width, batch, updates): the mean over the runs sharing them (seeds) of the mean over the critic's Linear
    layers of (RMS move, ratio to the chain's reach)}."""
    runs = {}
    for r in moves or []:
        if r["script"] == script:
            layers = [l for l in r["layers"] if l["network"] == "qf"]
            runs.setdefault((r["hidden_dim"], r["batch_size"], r["n_updates"]), []).append(
                (np.mean([l["rms_move"] for l in layers]), np.mean([l["ratio"] for l in layers])))
    return {key: tuple(float(x) for x in np.mean(each, axis=0)) for key, each in runs.items()}


def against_width(by_cell, gaps, moves=None):
    """[dict(width, n, each seed's gap, gap over the run, ratio, gap over the last two cycles, TD3's critic move at
    2M)]."""
    rows, moved = [], critic_moves(moves)
    for flag_set, width in WIDTHS.items():
        cell, base = ("td3_sc", flag_set), ("td3", flag_set)
        a = {r["seed"]: claims.run_measure(r) for r in by_cell.get(cell, [])}
        b = {r["seed"]: claims.run_measure(r) for r in by_cell.get(base, [])}
        seeds = sorted(a.keys() & b.keys())
        if not seeds:
            continue
        last = [np.mean([c["each"][s] for c in gaps[cell]["cycles"][-2:]]) for s in seeds] if cell in gaps else []
        at = [(n, v) for (w, bs, n), v in moved.items() if w == width and bs == width]
        move = max(at, key=lambda nv: nv[0])[1] if at else None  # the run's length (2M), not block 4's 100,000
        each = {s: a[s] - b[s] for s in seeds}
        rows.append(dict(width=width, n=len(seeds), each=each, gap=claims.t_ci(list(each.values())),
                         ratio=float(np.mean([a[s] for s in seeds]) / np.mean([b[s] for s in seeds])),
                         last_two=claims.t_ci(last) if last else None, critic_move=move))
    return rows


def fmt(interval, n, digits=1):
    return "-" if interval is None else claims.fmt(interval, n, digits)


def markdown(by_cell, rows, gaps, widths, moves):
    lines = ["| block | comparison | paired: A - B, 95 % t interval (each seed) | verdict | p | Holm's p | "
             "verdict, Holm |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        each = ", ".join(f"{s}: {d:+.1f}" for s, d in r["diffs"].items()) or "-"
        p = "-" if r["p"] is None else f"{r['p']:.3f}"
        h = "-" if r["holm"] is None else f"{r['holm']:.3f}"
        lines.append(f"| {r['block']} | {name(r)} | {fmt(r['paired'], len(r['diffs']))} ({each}) | "
                     f"**{r['paired_verdict']}** | {p} | {h} | {r['holm_verdict']} |")
    ran = sum(r["p"] is not None for r in rows)
    lines += ["", f"Holm's correction over the {ran} comparisons that ran (of {len(rows)})."]
    missing = sorted((NAMED | {ATTENTION[1]}) - set(by_cell) - CUT, key=label)
    if missing:  # not run yet, or cut when the grid ends
        lines += ["", "Cells with no finished run: " + "; ".join(map(label, missing)) + "."]
    if cut := sorted(CUT - set(by_cell), key=label):
        lines += ["", "Cells cut by the stop rule: " + "; ".join(map(label, cut)) + "."]
    lines += [""] + [f"- {line}" for line in shared_facts(rows)] if shared_facts(rows) else []
    lines += ["", "| SC cell | against | cycle | gap: SC - base, 95 % t interval | SC / base |",
              "| --- | --- | ---: | --- | ---: |"]
    for cell, g in gaps.items():
        for i, c in enumerate(g["cycles"], 1):
            lines.append(f"| {label(cell)} | {label(g['base'])} | {i} | {fmt(c['gap'], c['n'])} | {c['ratio']:.2f} |")
    lines += ["", "| width (hidden = batch) | seeds | TD3 + SC - TD3 over the run | TD3 + SC / TD3 | over the last "
              "two cycles | TD3's critic: RMS move at 2M, its ratio to the chain's reach (mean over seeds) |",
              "| ---: | ---: | --- | ---: | --- | --- |"]
    for w in widths:
        move = "-" if w["critic_move"] is None else f"{w['critic_move'][0]:.3f}, {w['critic_move'][1]:.2f}"
        lines.append(f"| {w['width']} | {w['n']} | {fmt(w['gap'], w['n'])} | {w['ratio']:.2f} | "
                     f"{fmt(w['last_two'], w['n'])} | {move} |")
    if moves:
        lines += ["", "| run | updates | hidden / batch | critic's Linear layers: RMS move (ratio to the chain's "
                  "reach) | actor's |", "| --- | ---: | --- | --- | --- |"]
        for m in moves:
            part = {net: ", ".join(f"{l['rms_move']:.3f} ({l['ratio']:.2f})" for l in m["layers"]
                                   if l["network"] == net) for net in ("qf", "actor")}
            lines.append(f"| {m['name']} | {m['n_updates']:,} | {m['hidden_dim']} / {m['batch_size']} | "
                         f"{part['qf']} | {part['actor']} |")
        lines += ["", "| run | critic's Linear layers: RMS at the end (at the draw) |", "| --- | --- |"]
        for m in moves:
            lines.append(f"| {m['name']} | " + ", ".join(f"{l['rms_final']:.3f} ({l['rms_initial']:.3f})"
                                                       for l in m["layers"] if l["network"] == "qf") + " |")
        chained = [m for m in moves if (m.get("chain") or {}).get("relative")]
        if chained:
            lines += ["", "| SC run | env step | the chain's distances at the last log: ||u_k - u_1|| / ||u_1||, "
                      "k = 2, 3, ... |", "| --- | ---: | --- |"]
            steady = {}
            for m in chained:
                lines.append(f"| {m['name']} | {m['chain']['step']:,} | "
                             + ", ".join(f"{v:.4f}" for v in m["chain"]["relative"]) + " |")
                steady[(len(m["chain"]["steady"]) + 1, m["chain"].get("kind", "authors"))] = m["chain"]
            for (k, kind), c in sorted(steady.items()):
                lines.append(f"| the {kind} K = {k} chain's steady state with u_1 held (1 - u_k / u_1); it decays "
                             f"u_1 by {c['steady_decay']:.2e} an update | - | "
                             + ", ".join(f"{v:.4f}" for v in c["steady"]) + " |")
    lines += ["", "| cell | runs | mean evaluation return over the run | each seed's | last evaluation | "
              "minutes a run (wall) |", "| --- | ---: | --- | --- | --- | ---: |"]
    for cell, rs in by_cell.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        m = [claims.run_measure(r) for r in rs]
        walls = [r["summary"].get("wall_time_s") for r in rs if r["summary"].get("wall_time_s")]
        lines.append(f"| {label(cell)} | {len(rs)} | {fmt(claims.t_ci(m), len(rs))} | "
                     + ", ".join(f"{r['seed']}: {v:.1f}" for r, v in zip(rs, m))
                     + f" | {fmt(claims.t_ci([r['summary']['eval_returns'][-1] for r in rs]), len(rs))} | "
                     + (f"{np.mean(walls) / 60:.0f}" if walls else "-") + " |")
    lines += ["", "| run | seed | commits | start (UTC) | end (UTC) | resumes | wall minutes |",
              "| --- | ---: | --- | --- | --- | ---: | ---: |"]
    for cell, rs in by_cell.items():
        for r in sorted(rs, key=lambda r: r["seed"]):
            p = r.get("provenance")
            if p is None:  # take two's runs, and runs no sweep launched
                continue
            wall = r["summary"].get("wall_time_s")
            commits = ", ".join(short_commit(c) for c in p["commits"])
            lines.append(f"| {label(cell)} | {r['seed']} | {commits} | {p['start']} | {p['end']} | {p['resumes']} | "
                         + (f"{wall / 60:.0f}" if wall else "-") + " |")
    return "\n".join(lines) + "\n"


def short_commit(commit):
    """A launch's commit, 7 hex digits and its "+dirty" mark; "?" where no git told it."""
    return "?" if not commit else commit[:7] + ("+dirty" if commit.endswith("+dirty") else "")


def span(by_cell):
    """The widths that ran at the paper's length, as "64-128" (the titles say what scale the figures show)."""
    ran = sorted({WIDTHS[f] for _, f in by_cell if f in WIDTHS}) or sorted({WIDTHS[f] for _, f in NAMED - CUT
                                                                           if f in WIDTHS})
    return f"{ran[0]}-{ran[-1]}" if len(ran) > 1 else str(ran[0])


def make_figures(by_cell, rows, gaps, widths, moves, out):
    """length_paired.png, length_gap_by_cycle.png, length_gap_vs_width.png, length_curves.png; returns their data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    data, ran = {}, [r for r in rows if r["diffs"]]
    fig, ax = plt.subplots(figsize=(10.5, 0.4 * len(ran) + 1.8))
    claims.paired_panel(ax, ran, [f"{r['block']}: {name(r)}" for r in ran])
    ax.set_xlabel("A - B, mean evaluation return over the run: per seed (dots), mean and 95 % t interval\n(green: "
                  "above 0, red: below 0, blue: neither; block 6 (e): attention, fast - slow)", fontsize=8)
    ax.set_title(f"cheetah, periodic severe drift, the paper's schedule (2M steps) at widths {span(by_cell)} "
                 "(the paper: 1024)\nblock 5: take two's protocol (100,000 steps, 256 / 256)", fontsize=8)
    plot.save(fig, out / "length_paired.png")
    data["length_paired.png"] = [dict(block=r["block"], comparison=name(r), diffs=r["diffs"], interval=r["paired"],
                                      verdict=r["paired_verdict"]) for r in ran]

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for cell, g in gaps.items():
        if cell[1].startswith("cpu"):
            continue
        x = np.arange(1, len(g["cycles"]) + 1)
        mean = np.array([c["gap"][0] for c in g["cycles"]])
        err = np.array([[c["gap"][0] - c["gap"][1], c["gap"][2] - c["gap"][0]] for c in g["cycles"]]).T
        ax.errorbar(x, mean, yerr=err, marker="o", ms=3, capsize=2, label=f"{label(cell)} - {label(g['base'])} "
                    f"({len(g['seeds'])} seed{'s' * (len(g['seeds']) != 1)})")
    ax.axhline(0, color="k", linewidth=0.8)
    ax.set_xlabel("drift cycle (250,000 env steps each)")
    ax.set_ylabel("SC - base, mean evaluation return in the cycle")
    if ax.get_legend_handles_labels()[0]:  # none before an SC cell and its base share a seed
        ax.legend(fontsize=8, title="mean and 95 % t interval over seeds", title_fontsize=8)
    ax.set_title(f"The gap by drift cycle, at the paper's length (2M steps), widths {span(by_cell)} (paper: 1024)",
                 fontsize=9)
    plot.save(fig, out / "length_gap_by_cycle.png")
    data["length_gap_by_cycle.png"] = {label(c): g for c, g in gaps.items() if not c[1].startswith("cpu")}

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for w in widths:
        mean, low, high = w["gap"]
        left.errorbar([w["width"]], [mean], yerr=[[mean - low], [high - mean]], fmt="D", color="tab:purple",
                      capsize=3)
        left.scatter([w["width"] * 1.06] * w["n"], list(w["each"].values()), s=12, color="0.4", zorder=3)
    left.axhline(0, color="k", linewidth=0.8)
    for ax in (left, right):  # the widths on a log axis, the paper's 1024 included
        ax.set_xscale("log", base=2)
        ax.set_xticks([64, 128, 256, 512, 1024], ["64", "128", "256", "512", "1024"])
        ax.set_xlim(45, 1450)
    left.set_xlabel("hidden = batch (the paper: 1024)")
    left.set_ylabel("TD3 + SC - TD3\n(mean evaluation return over the run)")
    left.set_title("the gap against width, 2M steps (dots: seeds)", fontsize=9)
    moved = critic_moves(moves)
    kinds = {}  # a legend entry per kind of run (update count; batch against width): labels on points overlap
    for (width, batch, updates), (rms, ratio) in sorted(moved.items()):
        kinds.setdefault((updates, "batch = hidden" if batch == width else f"batch {batch}"), []).append((width, ratio))
    for i, ((updates, batch), points) in enumerate(sorted(kinds.items(), key=lambda kv: (-kv[0][0], kv[0][1]))):
        right.scatter(*zip(*points), marker="os^v"[i % 4], s=30, label=f"{updates:,} updates, {batch}")
    if kinds:
        right.legend(fontsize=7)
    right.axhline(1, color="k", linewidth=0.8, linestyle="--")
    right.set_xlabel("hidden")
    right.set_ylabel("TD3 critic's RMS move from its init /\nthe K = 9 chain's steady-push reach")
    right.set_title("the diagnostic: how far the base's critic moved", fontsize=9)
    plot.save(fig, out / "length_gap_vs_width.png")
    data["length_gap_vs_width.png"] = dict(widths=widths, moves={str(k): v for k, v in moved.items()})

    pairs = [(("td3", f), ("td3_sc", f)) for f in WIDTHS] + [(("sf", "w64"), ("sf_sc", "w64"))]
    pairs = [p for p in pairs if all(by_cell.get(c) for c in p)]
    if pairs:
        fig, axes = plt.subplots(1, len(pairs), figsize=(4.5 * len(pairs), 3.6), squeeze=False)
        for ax, pair in zip(axes[0], pairs):
            d = plot.curves({label(c): by_cell[c] for c in pair})
            plot.plot_curves(ax, d, "evaluation return", names=str)
            data[f"length_curves.png: {label(pair[1])}"] = d
        plot.save(fig, out / "length_curves.png")
    return data


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", help="the grid's runs folder or a file written by plot.py --export")
    p.add_argument("--take-two", metavar="FILE", help="take two's export (docs/reproduction/runs.json): block 5's "
                   "pairs")
    p.add_argument("--moves", metavar="FILE", help="weight_moves.py --out's file: the diagnostic's columns")
    p.add_argument("--seeds", nargs="+", type=int, default=[2, 3, 4, 5, 6], help="the seeds that count")
    p.add_argument("--out", help="write the tables into this markdown file (default: print them)")
    p.add_argument("--figures", metavar="DIR", help="also draw the figures into DIR (and length.json)")
    args = p.parse_args(argv)
    for path in (args.runs, args.take_two, args.moves):
        if path and not Path(path).exists():
            print(f"error: no such folder or file: {path}", file=sys.stderr)
            return 2
    try:
        by_cell = cells(plot.load_runs(args.runs), plot.load_runs(args.take_two) if args.take_two else (),
                        set(args.seeds))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    moves = json.loads(Path(args.moves).read_text()) if args.moves else None
    rows = comparisons(by_cell)
    gaps = gaps_by_cycle(by_cell)
    widths = against_width(by_cell, gaps, moves)
    text = markdown(by_cell, rows, gaps, widths, moves)
    if args.figures:
        numbers = make_figures(by_cell, rows, gaps, widths, moves, Path(args.figures))
        (Path(args.figures) / "length.json").write_text(json.dumps(numbers, indent=1, default=str))
    claims.write_out(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
