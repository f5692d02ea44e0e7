"""Turn a runs folder into the paper's figures and tables (docs/experiments.md).

    python experiments/plot.py runs/paper --out figures/paper

Reads every finished run (summary.json with status "ok"; the sweep's sweep.json beside it names the cell) and,
for the attention figure, the TensorBoard events. One experiment is one (env id, drift, severity); a method is a
script, with its flag-set name when that is not the grid's default. For each experiment it writes
    curves_{exp}.png      evaluation return over env steps: mean and 95 % bootstrap CI over seeds
    auc_{exp}.png         area under the evaluation-return curve per method (mean, 95 % CI)
    steps_{exp}.png       four rooms: env steps to a good policy in each task segment (mean, 95 % CI)
    k_sweep_{exp}.png     AUC against K, the number of consolidation variables (SF = K 0), a line per chain
    attention_{exp}.png   cross-attention probability of each variable u_k over training (TB attention/u{k})
    capacity_{exp}.png    AUC against the number of parameters (runs saved with --save-model)
    samples_{exp}.png     where PPO ran: env samples used in training per method (summary global_step)
and per env id throughput_{env}.png (SPS per method); results.md holds one table per experiment, figures.json the
numbers behind every figure.

    python experiments/plot.py runs/paper --export runs.json   # the finished runs' numbers in one file
    python experiments/plot.py runs/paper --export runs.json --merge  # into it: its runs with no folder kept
    python experiments/plot.py runs.json --out figures/paper      # the same figures from that file
    python experiments/plot.py runs.json --seeds 2 3 4 --out figs  # only some seeds (a pilot's left out)

An export holds each run's cell, summary (machine paths left out), provenance (the commits it ran, its start and
end, its resumes: from the sweep's launches.jsonl) and attention series, and nothing else: a few kB a run, so a
sweep's results travel (and can be committed) without its run folders and checkpoints.
"""
import argparse
import json
import logging
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

import sweep  # its launch records give each run's provenance

DEFAULT_SETS = ("default", "paper")
SC_SCRIPTS = ("sf_sc", "dqn_sf_sc")  # the K sweep's SF+SC scripts; their base SF scripts count as K = 0
SF_SCRIPTS = {"sf": "sf_sc", "dqn_sf": "dqn_sf_sc"}
PAPER_NAMES = {  # the paper's name of each script (README's table); figures and tables show these
    "td3": "TD3", "td3_sc": "TD3 + SC", "sf": "SF", "sf_sc": "SF + SC", "td3_ewc": "TD3 + EWC", "sf_ewc": "SF + EWC",
    "td3_plast": "TD3 + P-last", "td3_cbp": "TD3 + CBP", "ppo": "PPO", "sf_sc_xattn": "SF + SC (cross-attention)",
    "dqn": "DQN", "dqn_sc": "DQN + SC", "dqn_sf": "SF", "dqn_sf_sc": "SF + SC", "dqn_ewc": "DQN + EWC",
    "dqn_sf_ewc": "SF + EWC", "dqn_plast": "DQN + P-last", "dqn_cbp": "DQN + CBP",
    "dqn_sf_sc_xattn": "SF + SC (cross-attention)"}
PANEL = 5  # methods per panel of a curves figure beyond which it is split into panels (each with SF + SC)
CI_NOTE = "mean over seeds, band: 95 % percentile bootstrap CI"
BAR_NOTE = "bars: mean over seeds, 95 % percentile bootstrap CI; dots: seeds"
FONT = 8  # pt, the smallest text of a figure (notes, legends, tick labels): readable at 100 % and as embedded
CHAINS = {"authors": "authors' chain (default)", "paper": "paper chain (Appendix B)"}  # --chain, docs/consolidation.md
# Saved args that are not the experiment's config (docs/experiments.md#one-cell-one-flag-set): the seed, where and
# how the run was kept and logged, and the speed flags, which change no result beyond float rounding
NOT_CONFIG = ("seed", "exp_name", "runs_dir", "resume", "progress", "checkpoint_frequency", "save_model", "track",
              "wandb_project_name", "wandb_entity", "cuda", "compile", "cudagraphs", "threads", "torch_deterministic")


def label(method):
    """The paper's name of a method ("sf_sc [k3]" -> "SF + SC [k3]")."""
    script, _, rest = method.partition(" ")
    return f"{PAPER_NAMES.get(script, script)}{' ' + rest if rest else ''}"


def colors(n):
    """n distinct colours (tab10, tab20 beyond 10, evenly spaced hues beyond 20)."""
    import matplotlib

    if n <= 10:
        return [matplotlib.colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        return [matplotlib.colormaps["tab20"](i) for i in range(n)]
    return [matplotlib.colormaps["hsv"](i / n) for i in range(n)]


# Statistics ------------------------------------------------------------------------------------------------------
def ci(values, confidence=0.95, n_resamples=10_000, seed=0):
    """(mean, low, high): the mean over seeds and its percentile bootstrap confidence interval (scipy). Along
    axis 0 for a 2-D array (seeds x points). One seed: the interval is the value itself."""
    data = np.asarray(values, dtype=float)
    mean = data.mean(axis=0)
    if data.shape[0] < 2 or np.all(data == data[0]):
        return mean, mean.copy(), mean.copy()
    from scipy.stats import bootstrap

    res = bootstrap((data,), np.mean, axis=0, vectorized=True, confidence_level=confidence, n_resamples=n_resamples,
                    method="percentile", rng=np.random.default_rng(seed))
    return mean, res.confidence_interval.low, res.confidence_interval.high


def fmt_ci(values, digits=1):
    if not len(values):
        return "-"
    if len(values) == 1:  # no interval from one seed
        return f"{float(values[0]):.{digits}f} (1 seed)"
    mean, low, high = (float(v) for v in ci(values))
    big = max(abs(mean), abs(low), abs(high))
    if big >= 1e5:
        return f"{mean:.3g} [{low:.3g}, {high:.3g}]"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


# Runs ------------------------------------------------------------------------------------------------------------
CELL_FIELDS = ("name", "script", "flag_set", "method", "env_id", "drift", "severity", "seed")
MACHINE_ARGS = ("runs_dir", "resume")  # summary args that hold this machine's paths


def load_runs(runs_dir):
    """Every run folder under runs_dir (its stale/ copies left out): dicts with the cell's fields and summary.
    runs_dir may also be a file written by --export: its runs, with their attention series and no folder."""
    if Path(runs_dir).is_file():
        return name_methods([dict(record, dir=None) for record in json.loads(Path(runs_dir).read_text())["runs"]])
    runs = []
    for path in sorted(Path(runs_dir).rglob("summary.json")):
        run_dir = path.parent
        if "stale" in run_dir.relative_to(runs_dir).parts:
            continue
        summary = json.loads(path.read_text())
        args = summary.get("args", {})
        manifest_path = run_dir.parent / "sweep.json"
        manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
        script = manifest.get("script", args.get("exp_name", run_dir.name.split("__")[1]))
        flag_set = manifest.get("flag_set", "default")
        name = manifest.get("name", run_dir.parent.name) if manifest else run_dir.name  # the cell, else the run
        runs.append(dict(dir=run_dir, name=name, summary=summary, args=args, script=script,
                         flag_set=flag_set, env_id=args.get("env_id", "?"), drift=args.get("drift", "?"),
                         severity=args.get("severity", "?"), seed=args.get("seed"),
                         provenance=provenance(run_dir.parent / sweep.LAUNCHES, path)))
    return name_methods(runs)


def provenance(launches_path, summary_path):
    """A run's commits, start, end and resumes, from the sweep's launches of its cell (the last fresh launch and
    the resumes after it: an earlier run folder went to stale/) and the time its summary was written; None for a
    run no sweep launched."""
    try:
        launches = [json.loads(line) for line in Path(launches_path).read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return None
    fresh = [i for i, launch in enumerate(launches) if launch.get("what") != "resume"]
    launches = launches[fresh[-1]:] if fresh else launches
    if not launches:
        return None
    return dict(commits=list(dict.fromkeys(launch.get("commit") for launch in launches)), start=launches[0]["time"],
                end=sweep.utc(Path(summary_path).stat().st_mtime),
                resumes=sum(launch.get("what") == "resume" for launch in launches))


def name_methods(runs):
    """A run's method: its script, with " [flag set]" unless the set is a default one or the grid's base set (the
    set most runs share, e.g. a CPU grid's sizes), so only the variants (a K sweep's sets) carry a name."""
    sets = [r["flag_set"] for r in runs]
    base = set(DEFAULT_SETS) | ({max(sorted(set(sets)), key=sets.count)} if sets else set())  # a tie: the first
    for run in runs:
        run["method"] = run["script"] if run["flag_set"] in base else f"{run['script']} [{run['flag_set']}]"
    return runs


def export(runs, path, merge=False):
    """Write the finished runs (cell fields, summary without machine paths, attention series) into one JSON file.
    merge: keep the records the file already holds for runs that `runs` lacks (their folders lost with a machine:
    the export is the lasting record); a run in both is taken from `runs`. Returns (written, kept from the file)."""
    records = []
    for run in runs:
        if run["summary"].get("status") != "ok":
            continue
        args = {k: v for k, v in run["args"].items() if k not in MACHINE_ARGS}
        summary = {k: v for k, v in run["summary"].items() if k != "args"}
        records.append({**{k: run[k] for k in CELL_FIELDS}, "summary": summary, "args": args,
                        "provenance": run.get("provenance"), "attention": attention_series(run)})
    kept = kept_records(records, json.loads(Path(path).read_text())["runs"]) if merge else []
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(dict(runs=sorted(records + kept, key=lambda r: r["name"])), indent=0))
    return len(records), len(kept)


def kept_records(new, old):
    """The records of `old` whose run (by name) is not in `new`: what a merge keeps of a file's earlier records."""
    names = {r["name"] for r in new}
    return [r for r in old if r["name"] not in names]


def run_id(run):
    return run["dir"].name if run["dir"] is not None else run["name"]


def differing_flags(runs, leave_out=()):
    """The config args (saved args but NOT_CONFIG and leave_out) whose values differ between runs. An arg some runs
    lack (saved before the flag existed) is not compared."""
    keys = set.intersection(*(set(r["args"]) for r in runs)) - set(NOT_CONFIG) - set(leave_out) if runs else set()
    return sorted(k for k in keys if len({json.dumps(r["args"][k], sort_keys=True) for r in runs}) > 1)


def flag_values(run, flags):
    """'--hidden-dim 32, --total-timesteps 2000': the run's values of these args, as flags."""
    return ", ".join(f"--{k.replace('_', '-')} {run['args'][k]}" for k in flags)


def one_per_seed(runs, what, stream=None):
    """The runs with a repeated seed counted once (the first by run folder), with a warning naming them."""
    by_seed = defaultdict(list)
    for run in sorted(runs, key=run_id):
        by_seed[run["seed"]].append(run)
    for seed, same in sorted(by_seed.items(), key=lambda kv: str(kv[0])):
        if len(same) > 1:
            print(f"warning: seed {seed} of {what} is in {len(same)} runs ({', '.join(map(run_id, same))}); "
                  f"counted once ({run_id(same[0])})", file=stream or sys.stderr)
    return [same[0] for same in by_seed.values()]


def split_cells(method, runs):
    """{method: runs} when the runs share one flag set, else one cell per set of values of the flags they differ in,
    named by them: "sf_sc [--hidden-dim 32]" (a method is one flag set; docs/experiments.md)."""
    flags = differing_flags(runs)
    if not flags:
        return {method: runs}
    cells = defaultdict(list)
    for run in runs:
        cells[f"{method} [{flag_values(run, flags)}]"].append(run)
    return dict(cells)


def experiments(runs, stream=None):
    """{(env_id, drift, severity): {method: [runs with status ok]}} in a stable order: runs of one method that differ
    in flags are split into cells named by those flags, and a seed counts once in each cell."""
    groups = defaultdict(lambda: defaultdict(list))
    for run in runs:
        if run["summary"].get("status") == "ok":
            groups[(run["env_id"], run["drift"], run["severity"])][run["method"]].append(run)
    out = {}
    for key, methods in sorted(groups.items()):
        cells = {name: cell for method, rs in methods.items() for name, cell in split_cells(method, rs).items()}
        out[key] = {name: one_per_seed(cell, f"{label(name)} ({title(key)})", stream)
                    for name, cell in sorted(cells.items())}
    return out


def exp_name(key):
    return "__".join(key)


def curves(methods):
    """{method: dict(x, mean, low, high, seeds)}: evaluation return on the steps all its seeds share."""
    out = {}
    for method, runs in methods.items():
        n = min(len(r["summary"]["eval_steps"]) for r in runs)
        if n == 0:
            continue
        x = runs[0]["summary"]["eval_steps"][:n]
        y = np.array([r["summary"]["eval_returns"][:n] for r in runs], dtype=float)
        mean, low, high = ci(y)
        out[method] = dict(x=list(map(float, x)), mean=mean.tolist(), low=np.asarray(low).tolist(),
                           high=np.asarray(high).tolist(), seeds=sorted(r["seed"] for r in runs))
    return out


def per_method(methods, value):
    """{method: dict(mean, low, high, values, seeds)} of a scalar per run (runs where it is None left out)."""
    out = {}
    for method, runs in methods.items():
        pairs = [(value(r), r["seed"]) for r in runs]
        pairs = [(v, s) for v, s in pairs if v is not None]
        if pairs:
            values = [v for v, _ in pairs]
            mean, low, high = (float(v) for v in ci(values))
            out[method] = dict(mean=mean, low=low, high=high, values=values, seeds=sorted(s for _, s in pairs))
    return out


def segment_steps(run):
    """Four rooms: env steps to a good policy in each task segment (summary steps_to_threshold_length, the
    paper's figure: episode length only); a segment that never got there counts its whole length."""
    steps = run["summary"].get("steps_to_threshold_length")
    if steps is None:
        return None
    cap = run["args"].get("steps_per_task")
    return [cap if s is None else s for s in steps]


def steps_to_good(run):
    steps = segment_steps(run)
    return None if not steps else float(sum(steps))


def consolidation_k(run):
    if run["script"] in SC_SCRIPTS:
        return run["args"].get("num_consolidation_variables")
    return 0 if run["script"] in SF_SCRIPTS else None


def consolidation_chain(run):
    """A consolidation run's chain (--chain); one saved before the flag existed ran the paper chain."""
    return run["args"].get("chain", "paper")


def k_sweep(methods):
    """{line: {K: runs}}: a line per chain, K = 0 its SF runs; runs that differ in other flags than K and the chain
    are lines of their own. Only lines with two or more K of the consolidation script: a grid of one K is no sweep."""
    runs = [r for rs in methods.values() for r in rs if consolidation_k(r) is not None]
    flags = differing_flags(runs, leave_out=("num_consolidation_variables", "chain"))
    sf_runs, lines = defaultdict(list), defaultdict(lambda: defaultdict(list))
    for run in runs:
        other = flag_values(run, flags)
        if consolidation_k(run) == 0:
            sf_runs[other].append(run)
        else:
            chain = CHAINS.get(consolidation_chain(run), f"{consolidation_chain(run)} chain")
            lines[f"{chain}{', ' + other if other else ''}", other][consolidation_k(run)].append(run)
    out = {}
    for (line, other), by_k in sorted(lines.items(), key=lambda kv: -sum(map(len, kv[1].values()))):  # most first
        if len(by_k) >= 2:
            out[line] = {k: v for k, v in [(0, sf_runs[other])] + sorted(by_k.items()) if v}
    return out


def param_count(run):
    """The number of parameters in the run's saved model ({exp_name}.pt, --save-model), or None."""
    path = run["dir"] and run["dir"] / f"{run['args'].get('exp_name')}.pt"
    if path is None or not path.exists():
        return None
    import torch

    def count(obj):
        if isinstance(obj, torch.Tensor):
            return obj.numel()
        if isinstance(obj, dict):
            return sum(count(v) for v in obj.values())
        if isinstance(obj, (list, tuple)):
            return sum(count(v) for v in obj)
        return 0

    return count(torch.load(path, map_location="cpu", weights_only=True))


def attention_series(run):
    """{u_k: [[step, value], ...]} of a run's TensorBoard tags attention/u{k} (an exported run: its copy)."""
    if run["dir"] is None:
        return run.get("attention") or {}
    return scalar_series(run, "attention/u")


def scalar_series(run, prefix):
    """{tag without its namespace: [[step, value], ...]} of a run folder's TensorBoard tags starting with prefix."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # a resumed run's steps logged after its checkpoint are purged by design (the resume logs them again), which
    # TensorBoard reports as "out of order ... TensorFlow restart": not news here
    logging.getLogger("tensorboard").setLevel(logging.ERROR)
    events = EventAccumulator(str(run["dir"]), size_guidance={"scalars": 0})
    events.Reload()
    return {tag.split("/", 1)[1]: [[e.step, e.value] for e in events.Scalars(tag)]
            for tag in events.Tags()["scalars"] if tag.startswith(prefix)}


def attention(methods):
    """{method: {u_k: dict(x, mean, low, high, seeds)}} of the TensorBoard tags attention/u{k}."""
    out = {}
    for method, runs in methods.items():
        series = defaultdict(list)
        for run in runs:
            for var, points in attention_series(run).items():
                series[var].append(dict(map(tuple, points)))
        if not series:
            continue
        out[method] = {}
        for var, per_seed in sorted(series.items(), key=lambda kv: int(kv[0][1:])):
            steps = sorted(set.intersection(*(set(s) for s in per_seed)))
            mean, low, high = ci(np.array([[s[t] for t in steps] for s in per_seed]))
            out[method][var] = dict(x=steps, mean=mean.tolist(), low=np.asarray(low).tolist(),
                                    high=np.asarray(high).tolist(), seeds=len(per_seed))
    return out


# Figures ---------------------------------------------------------------------------------------------------------
def title(key):
    env_id, drift, severity = key
    return f"{env_id}, drift {drift}, {severity}"


def plot_curves(ax, data, ylabel, palette=None, names=label, outside=False):
    palette = palette or dict(zip(data, colors(len(data))))
    for name, d in data.items():
        seeds = len(d["seeds"]) if isinstance(d["seeds"], list) else d["seeds"]
        ax.plot(d["x"], d["mean"], color=palette[name], label=f"{names(name)} ({seeds} seeds)")
        ax.fill_between(d["x"], d["low"], d["high"], color=palette[name], alpha=0.2, linewidth=0)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    where = dict(loc="upper left", bbox_to_anchor=(1.01, 1)) if outside else {}
    ax.legend(fontsize=FONT, title=CI_NOTE.replace(", band", "\nband"), title_fontsize=FONT, **where)


def panels(methods):
    """The curves figure's panels: all methods in one up to PANEL, else groups of PANEL-1 in order, each panel with
    the paper's method (SF + SC) drawn too as the reference."""
    methods = list(methods)
    if len(methods) <= PANEL:
        return [methods]
    ref = next((m for m in methods if m in SC_SCRIPTS), None)
    rest = [m for m in methods if m != ref]
    size = PANEL - (ref is not None)
    return [([ref] if ref else []) + rest[i:i + size] for i in range(0, len(rest), size)]


def plot_bars(ax, data, ylabel):
    labels = list(data)
    means = [data[m]["mean"] for m in labels]
    err = [[data[m]["mean"] - data[m]["low"] for m in labels], [data[m]["high"] - data[m]["mean"] for m in labels]]
    ax.bar(range(len(labels)), means, yerr=err, capsize=3, color=colors(len(labels)))
    for i, m in enumerate(labels):
        ax.scatter(dot_offsets(len(data[m]["values"])) + i, data[m]["values"], color="k", s=8, zorder=3)
    ax.set_xticks(range(len(labels)), [label(m) for m in labels], rotation=30, ha="right", fontsize=FONT)
    ax.set_ylabel(ylabel)
    ax.set_xlabel(BAR_NOTE, fontsize=FONT)


def dot_offsets(n, centre=0.25, spread=0.1):
    """x offsets of n seed dots from their bar's centre: right of the error bar (whose caps sit at the 2-seed
    interval's ends, the seeds themselves), spread evenly so equal values stay apart."""
    return centre + (np.linspace(-spread, spread, n) if n > 1 else np.zeros(1))


def save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)


def make_figures(runs, out):
    """Write every figure and results.md into out; returns {figure file: the data behind it}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    figures = {}
    exps = experiments(runs)
    for key, methods in exps.items():
        name = exp_name(key)
        data = curves(methods)
        groups, palette = panels(data), dict(zip(data, colors(len(data))))
        # panels one under another, each legend beside its curves: as wide as one panel, readable where embedded
        fig, axes = plt.subplots(len(groups), 1, figsize=(8.5, 3.6 * len(groups)), squeeze=False, sharey=True)
        for ax, group in zip(axes[:, 0], groups):
            plot_curves(ax, {m: data[m] for m in group}, "evaluation return", palette, outside=True)
            ax.set_title(title(key))
        save(fig, out / f"curves_{name}.png")
        figures[f"curves_{name}.png"] = data

        data = per_method(methods, lambda r: r["summary"].get("auc"))
        fig, ax = plt.subplots(figsize=(6, 4))
        plot_bars(ax, data, "AUC of the evaluation return")
        ax.set_title(title(key))
        save(fig, out / f"auc_{name}.png")
        figures[f"auc_{name}.png"] = data

        if key[0] == "fourrooms":
            data = {}
            for method, rs in methods.items():
                raw = [r["summary"].get("steps_to_threshold_length") for r in rs]
                segs = [segment_steps(r) for r in rs]
                raw, segs = [a for a, s in zip(raw, segs) if s], [s for s in segs if s]
                if segs:
                    n = min(map(len, segs))
                    mean, low, high = ci(np.array([s[:n] for s in segs], dtype=float))
                    data[method] = dict(mean=mean.tolist(), low=np.asarray(low).tolist(),
                                        high=np.asarray(high).tolist(), seeds=len(segs),
                                        unsolved=[sum(a[j] is None for a in raw) for j in range(n)])
            if data:
                fig, ax = plt.subplots(figsize=(8, 4))
                width = 0.8 / len(data)
                for (method, d), color in zip(data.items(), colors(len(data))):
                    i = list(data).index(method)
                    xs = np.arange(len(d["mean"])) + i * width
                    err = [np.subtract(d["mean"], d["low"]), np.subtract(d["high"], d["mean"])]
                    bars = ax.bar(xs, d["mean"], width, yerr=err, capsize=2, label=label(method), color=color)
                    for bar, x, unsolved, high in zip(bars, xs, d["unsolved"], d["high"]):
                        if unsolved:  # a seed that never got there counts the whole segment: say so on the bar
                            bar.set_hatch("//")
                            ax.text(x, max(bar.get_height(), high), f"{unsolved}/{d['seeds']}\nnever", ha="center",
                                    va="bottom", fontsize=FONT)  # above the error bar's cap
                n = max(len(d["mean"]) for d in data.values())
                ax.set_xticks(np.arange(n) + 0.4 - width / 2, [f"segment {s + 1}" for s in range(n)])
                ax.set_ylabel("env steps to a good policy")
                ax.margins(y=0.15)  # room for the "never" counts
                ax.legend(fontsize=FONT, loc="upper left", bbox_to_anchor=(1.01, 1))  # beside the bars
                ax.set_xlabel("mean over seeds, 95 % bootstrap CI; hatched: k/n seeds never got there (counted as "
                              "the whole segment)", fontsize=FONT)
                ax.set_title(title(key))
                save(fig, out / f"steps_{name}.png")
                figures[f"steps_{name}.png"] = data

        lines = k_sweep(methods)
        if lines:
            data, (fig, ax) = {}, plt.subplots(figsize=(6, 4))
            for line, by_k in lines.items():
                points = per_method(by_k, lambda r: r["summary"].get("auc"))
                ax.errorbar(list(points), [d["mean"] for d in points.values()],
                            yerr=[[d["mean"] - d["low"] for d in points.values()],
                                  [d["high"] - d["mean"] for d in points.values()]], marker="o", capsize=3,
                            label=line)
                data[line] = {str(k): d for k, d in points.items()}
            ax.set_xticks(sorted({int(k) for points in data.values() for k in points}))
            ax.set_xlabel("K, consolidation variables (0: SF)")
            ax.set_ylabel("AUC of the evaluation return")
            ax.legend(fontsize=FONT, title="mean over seeds, 95 % bootstrap CI", title_fontsize=FONT)
            ax.set_title(title(key))
            save(fig, out / f"k_sweep_{name}.png")
            figures[f"k_sweep_{name}.png"] = data

        if any(r["script"].startswith("ppo") for rs in methods.values() for r in rs):
            data = per_method(methods, lambda r: r["summary"].get("global_step"))
            fig, ax = plt.subplots(figsize=(6, 4))
            plot_bars(ax, data, "env samples used in training")
            ax.set_title(title(key))
            save(fig, out / f"samples_{name}.png")
            figures[f"samples_{name}.png"] = data

        data = attention(methods)
        if data:
            fig, axes = plt.subplots(1, len(data), figsize=(6 * len(data), 4), squeeze=False)
            for ax, (method, d) in zip(axes[0], data.items()):
                plot_curves(ax, {k: {**v, "seeds": v["seeds"]} for k, v in d.items()}, "attention probability",
                            names=str)
                ax.set_title(f"{label(method)}: {title(key)}")
            save(fig, out / f"attention_{name}.png")
            figures[f"attention_{name}.png"] = data

        data = {}
        for method, rs in methods.items():
            counts = {param_count(r) for r in rs}
            if len(counts) == 1 and None not in counts:
                data[method] = dict(params=counts.pop(), **per_method({method: rs},
                                                                      lambda r: r["summary"].get("auc"))[method])
        if data:
            fig, ax = plt.subplots(figsize=(6, 4))
            for (method, d), color in zip(data.items(), colors(len(data))):
                ax.errorbar([d["params"]], [d["mean"]], yerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]],
                            marker="*" if "sf_sc" in method else "o", markersize=10 if "sf_sc" in method else 6,
                            capsize=3, color=color, label=label(method), linestyle="none")
            ax.set_xscale("log")
            ax.set_xlabel("parameters")
            ax.set_ylabel("AUC of the evaluation return")
            ax.legend(fontsize=FONT, title="mean over seeds, 95 % percentile bootstrap CI", title_fontsize=FONT)
            ax.set_title(title(key))
            save(fig, out / f"capacity_{name}.png")
            figures[f"capacity_{name}.png"] = data

    by_env = defaultdict(lambda: defaultdict(list))
    for (env_id, _, _), methods in exps.items():
        for method, rs in methods.items():
            by_env[env_id][method] += rs
    for env_id, methods in sorted(by_env.items()):
        data = per_method(dict(sorted(methods.items())), lambda r: r["summary"].get("sps"))
        fig, ax = plt.subplots(figsize=(6, 4))
        plot_bars(ax, data, "training steps per second")
        ax.set_title(f"{env_id}: throughput (all drifts and severities)")
        save(fig, out / f"throughput_{env_id}.png")
        figures[f"throughput_{env_id}.png"] = data

    (out / "results.md").write_text(tables(exps, runs))
    (out / "figures.json").write_text(json.dumps(figures, indent=1, default=float))
    return figures


def tables(exps, runs):
    """One markdown table per experiment: method, seeds, final return, AUC, steps to a good policy, SPS."""
    lines = ["# Results", "", "Each value: mean over seeds [95 % percentile bootstrap CI] (one seed: no interval). "
             "Steps to a good policy "
             "(four rooms): the sum over task segments of the env steps to the first evaluation with mean episode "
             "length below the threshold (a segment that never got there counts its whole length).", ""]
    unfinished = [r for r in runs if r["summary"].get("status") != "ok"]
    if unfinished:
        lines += [f"Left out, not finished: {len(unfinished)} runs ("
                  + ", ".join(sorted(f"{r['name']}: {r['summary'].get('status')}" for r in unfinished)) + ").",
                  ""]
    for key, methods in exps.items():
        lines += [f"## {title(key)}", "", "| method | seeds | final return | AUC | steps to a good policy | SPS |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for method, rs in methods.items():
            def col(f, digits=1):
                return fmt_ci([v for v in map(f, rs) if v is not None], digits)

            lines.append(f"| {label(method)} | {len(rs)} | {col(lambda r: r['summary'].get('final_eval_return'))} | "
                         f"{col(lambda r: r['summary'].get('auc'))} | {col(steps_to_good, 0)} | "
                         f"{col(lambda r: r['summary'].get('sps'))} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs_dir", help="a runs folder (a sweep's --runs-dir, or any folder of run folders), or a file "
                   "written by --export")
    p.add_argument("--out", help="where the PNGs and results.md go (default: RUNS_DIR/figures)")
    p.add_argument("--seeds", nargs="+", type=int, help="only these seeds (default: all)")
    p.add_argument("--export", metavar="FILE", help="write the finished runs' numbers into FILE (JSON) instead of "
                   "the figures")
    p.add_argument("--merge", action="store_true", help="with --export: keep the runs FILE already holds that the "
                   "runs folder no longer has (a folder lost with its machine); a run in both comes from the folder")
    args = p.parse_args(argv)
    if args.merge and not (args.export and Path(args.export).is_file()):
        print("error: --merge needs --export FILE, an existing export to merge into", file=sys.stderr)
        return 2
    runs_dir = Path(args.runs_dir)
    if not runs_dir.exists():
        print(f"error: no such folder or file: {runs_dir}", file=sys.stderr)
        return 2
    try:
        runs = load_runs(runs_dir)
    except (ValueError, KeyError, TypeError) as e:
        if runs_dir.is_dir():  # a broken summary.json in a folder is not bad input of ours: let it show
            raise
        print(f"error: {runs_dir} is not a file written by --export ({e!r})", file=sys.stderr)
        return 2
    runs = [r for r in runs if not args.seeds or r["seed"] in args.seeds]
    if not any(r["summary"].get("status") == "ok" for r in runs):
        print(f"error: no finished run (summary.json with status ok) under {runs_dir}", file=sys.stderr)
        return 2
    if args.export:
        try:
            n, kept = export(runs, args.export, merge=args.merge)
        except (ValueError, KeyError, TypeError) as e:
            print(f"error: {args.export} is not a file written by --export ({e!r}); nothing written", file=sys.stderr)
            return 2
        print(f"{n} finished runs in {args.export}" + (f", and {kept} kept from it" if args.merge else ""),
              file=sys.stderr)
        return 0
    out = Path(args.out) if args.out else (runs_dir.parent if runs_dir.is_file() else runs_dir) / "figures"
    figures = make_figures(runs, out)
    print(f"{len(figures)} figures and results.md in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
