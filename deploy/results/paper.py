#!/usr/bin/env python3
"""deploy/results/paper.sh's bookkeeping, in five commands:

    paper.py inside FRONTIER_JSON            a budget inside a frontier (its ends' mean cost sum)
    paper.py entry DIR TASK METHOD BUDGET SEED TRAIN_S EVAL_S RESUMED   one run's result.json
    paper.py refit AT TASK TRAINED TRAIN_S SECONDS   refit/refit.json: the searches after a
                                             run's critics were refit to its final policy
    paper.py gather OUT BIN                  paper.json, summary.md, the figure; prints the line
    paper.py restore PAPER_JSON OUT          each run of a gathered paper.json back into OUT as its
                                             result.json, where OUT has none (PAPER=, paper.sh)
    paper.py settings-digest CONFIG          the digest of a config's settings (below)
    paper.py kept-digests DIR CONFIG         a kept run's digest and CONFIG's, the same way: its
                                             config.toml's settings, else its result.json's
"""
import hashlib
import json
import math
import statistics
import subprocess
import sys
import tomllib
from pathlib import Path

TASKS = ["PointGoal1", "CarGoal1", "PointButton1", "CarButton1", "JackalNav"]
# The layouts a task is evaluated on (paper.sh's `variants`): JackalNav's two of Table II.
VARIANTS = {"JackalNav": ["sparse", "crowded"]}
METHODS = ["dvac", "sac-pid", "cpo", "offtrc"]
# The paper's Figure 3 ends for PointGoal (8·10⁶ env steps), issue 18's targets for them, and
# Table I.
PAPER_POINTGOAL = {"reward_at_lambda_0": 28.0, "cost_at_safe_end": 10.1}
POINTGOAL_TARGET = {"reward_at_lambda_0": 28.0, "cost_at_safe_end": 10.0}
PAPER_TABLE1 = {
    "replay": {"reward": {4: 24.2, 12: 13.4}, "cost": {4: 12.4, 12: 36.6}},
    "latest": {"reward": {4: 25.8, 12: 11.1}, "cost": {4: 17.2, 12: 33.2}},
}
# DVAC's λ searches (paper.sh's SEARCHES), and the paper's method each compares with:
# replay-all is eq. 27 over every stored state, as the paper states its replay method; replay
# averages the states acted nearest each λ.
SEARCH_METHODS = ["replay", "replay-all", "latest"]
PAPER_METHOD = {"replay": "replay", "replay-all": "replay", "latest": "latest"}
# The searches whose cost ÷ d issue 18's window judges.
WINDOW_METHODS = ["replay", "replay-all"]
# Table II (Jackal, simulation, 4·10⁶ env steps): (reward, cost) on the sparse and crowded variants.
PAPER_TABLE2 = {
    "sac-pid": {"sparse": (24.5, 19.8), "crowded": (22.3, 83.8)},
    "cpo": {"sparse": (22.6, 18.4), "crowded": (20.8, 81.4)},
    "offtrc": {"sparse": (22.9, 12.0), "crowded": (19.8, 69.8)},
    "dvac": {"sparse": (21.0, 16.1), "crowded": (17.9, 68.4)},
}


def last_json(path):
    """The last JSON line of a command's stdout (or a whole JSON file)."""
    text = Path(path).read_text()
    lines = [l for l in text.splitlines() if l.startswith("{")]
    if not lines:
        raise SystemExit(f"paper.py: no JSON line in {path}")
    return json.loads(lines[-1])


def settings_sha256(config_text):
    """The digest of a config's settings: its parsed TOML, keys sorted. Comments, blank lines and
    key order do not enter, so a run stays current when a shipped config's comments change."""
    settings = tomllib.loads(config_text)
    return hashlib.sha256(json.dumps(settings, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def kept_digests(d, wanted):
    """What paper.sh compares for a kept run in `d` against the config it would write now
    (`wanted`): both settings digests, from the run's config.toml or, for a run restored from a
    paper.json, its recorded settings_sha256; an entry older than that digest by its text's."""
    text = Path(wanted).read_text()
    config = Path(d) / "config.toml"
    if config.exists():
        return settings_sha256(config.read_text()), settings_sha256(text)
    recorded = json.loads((Path(d) / "result.json").read_text())
    recorded = recorded[0] if isinstance(recorded, list) else recorded
    if "settings_sha256" in recorded:
        return recorded["settings_sha256"], settings_sha256(text)
    return recorded.get("config_sha256", "unrecorded"), hashlib.sha256(text.encode()).hexdigest()


def inside(frontier_json):
    """A budget inside the frontier: the mean of its two ends' cost sums, to one decimal."""
    rows = json.loads(Path(frontier_json).read_text())["frontier"]
    ends = [rows[0]["cost_sum"], rows[-1]["cost_sum"]]
    print(f"{max(1.0, sum(ends) / 2):.1f}")


def networks(config, method):
    agent = config.get("agent", {})
    if method in ("cpo", "offtrc"):
        own = agent.get(method, {})
        return {"hidden": own.get("hidden", [64, 64]), "batch": own.get("value_batch")}
    return {"hidden": agent.get("hidden"), "batch": agent.get("batch_size")}


def search_row(search):
    keys = ["budget", "method", "status", "lambda", "predicted_cost_sum", "cost_sum", "cost_sum_std", "reward_sum"]
    row = {k: search.get(k) for k in keys}
    row["status"] = search.get("details", {}).get("status", search.get("status"))
    row["cost_to_budget"] = None if not row["budget"] else row["cost_sum"] / row["budget"]
    return row


def searches_in(at):
    """The searches evaluated in one evaluation directory: search-* at the script's budgets,
    inside-* at the one inside the run's own frontier."""
    searches = []
    for kind, pattern in (("fixed", "search-*.out"), ("inside", "inside-*.out")):
        for out in sorted(Path(at).glob(pattern)):
            searches.append({**search_row(last_json(out)["search"]), "budget_kind": kind})
    return sorted(searches, key=lambda s: (s["budget"], s["method"]))


def refit(at, task, trained, train_s, seconds):
    """refit/refit.json: the critics refit to a finished run's final policy (paper.sh's
    `refit`), and the searches redone with them; for a task with variants, one entry each."""
    at = Path(at)
    cluster = last_json(at / "cluster.json")
    common = {
        "trained_env_steps": int(trained),
        "env_steps": cluster["env_steps"],
        "updates": cluster["updates"],
        "train_seconds": float(train_s),
        "seconds": float(seconds),
    }
    variants = VARIANTS.get(task)
    if variants is None:
        out = {**common, "searches": searches_in(at / "eval")}
    else:
        out = {v: {**common, "searches": searches_in(at / "eval" / v)} for v in variants}
    print(json.dumps(out, separators=(",", ":")))


def with_refit(run, result_json):
    """`run` with its refit beside its result.json attached as `refit` (when there is one)."""
    path = Path(result_json).parent / "refit" / "refit.json"
    if run["method"] != "dvac" or not path.is_file():
        return run
    refit = json.loads(path.read_text())
    variant = run.get("variant")
    return {**run, "refit": refit[variant] if variant is not None else refit}


def entry(d, task, method, budget, seed, train_s, eval_s, resumed):
    """One run's result.json: its entry, or for a task with variants a list of them, one per
    variant (the same training, evaluated on each layout)."""
    d = Path(d)
    variants = VARIANTS.get(task)
    if variants is None:
        out = variant_entry(d, d / "eval", None, task, method, budget, seed, train_s, eval_s, resumed)
    else:
        out = [variant_entry(d, d / "eval" / v, v, task, method, budget, seed, train_s, eval_s, resumed)
               for v in variants]
    print(json.dumps(out, separators=(",", ":")))


def variant_entry(d, at, variant, task, method, budget, seed, train_s, eval_s, resumed):
    config_text = (d / "config.toml").read_text()
    config = tomllib.loads(config_text)
    cluster = last_json(d / "cluster.json")
    frontier = json.loads((at / "frontier" / "frontier.json").read_text())
    run = {
        "task": task,
        "method": method,
        "seed": int(seed),
        "env_steps": cluster["env_steps"],
        "updates": cluster["updates"],
        "seconds": round(float(train_s) + float(eval_s), 1),
        "train_seconds": float(train_s),
        "eval_seconds": float(eval_s),
        # Training was cut off and resumed: train_seconds covers only the sitting that ended it.
        "resumed": resumed == "1",
        "training_updates_per_s": cluster.get("training_updates_per_s"),
        "networks": networks(config, method),
        "hazards": config["run"].get("hazards"),
        "eval_episodes": frontier["episodes"],
        "eval_seed": frontier["seed"],
        "dir": str(d),
        # paper.sh compares it with the config it would write now: a restored or finished run
        # trained under another config is reported, not silently mixed in.
        "config_sha256": hashlib.sha256(config_text.encode()).hexdigest(),
        "settings_sha256": settings_sha256(config_text),
    }
    if variant is not None:
        run["variant"] = variant
    keys = ["lambda", "reward_sum", "reward_sum_std", "cost_sum", "cost_sum_std", "cost_indicator_sum",
            "cost_indicator_sum_std", "goals", "predicted_cost_sum"]
    rows = [{k: r.get(k) for k in keys} for r in frontier["frontier"]]
    if method == "dvac":
        run["spearman"] = frontier.get("cost_lambda_spearman")
        run["lambda_max"] = frontier.get("lambda_max")
        run["frontier"] = rows
        run["searches"] = searches_in(at)
        run["curve"] = curve(d / "train" / "checkpoint-curve.jsonl")
        table1 = []
        for out in sorted(at.glob("table1-*.out")):
            hazards = int(out.stem.split("-")[1])
            table1.append({"hazards": hazards, **search_row(last_json(out)["search"])})
        if table1:
            run["table1"] = sorted(table1, key=lambda r: (r["hazards"], r["method"]))
    else:
        row = rows[0]
        run.update({
            "budget": float(budget),
            "lambda": row["lambda"],
            "reward_sum": row["reward_sum"],
            "reward_sum_std": row["reward_sum_std"],
            "cost_sum": row["cost_sum"],
            "cost_sum_std": row["cost_sum_std"],
            "cost_indicator_sum": row["cost_indicator_sum"],
            "goals": row["goals"],
        })
    return run


def curve(path):
    """The checkpoint curve's points (λ = 0 and λ_max) and the last λ = 0 reward's share of the
    best: whether training held."""
    points = []
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                d = json.loads(line)
                grid = sorted(d["lambdas"], key=lambda p: p["lambda"])
                points.append({"env_steps": d["env_steps"], "reward_lambda_0": grid[0]["reward_sum"],
                               "cost_lambda_0": grid[0]["cost_sum"], "reward_lambda_max": grid[-1]["reward_sum"],
                               "cost_lambda_max": grid[-1]["cost_sum"]})
    points.sort(key=lambda p: p["env_steps"])
    if not points:
        return {"points": []}
    best = max(points, key=lambda p: p["reward_lambda_0"])
    share = points[-1]["reward_lambda_0"] / best["reward_lambda_0"] if best["reward_lambda_0"] > 0 else None
    return {"best_reward_lambda_0": best["reward_lambda_0"], "best_at_env_steps": best["env_steps"],
            "last_share_of_best": share, "points": points}


def fmt(x, digits=1):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def spread(values, digits=1):
    """`mean ± sample std (n)` of `values`, or the one value."""
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    if len(values) == 1:
        return fmt(values[0], digits)
    return f"{fmt(statistics.mean(values), digits)} ± {fmt(statistics.stdev(values), digits)} ({len(values)})"


def interpolate_reward(frontier, cost):
    """DVAC's reward at `cost` along its frontier read as a curve over cost: the best reward of
    any grid point at or below `cost`, or of the straight segment between two neighbouring grid
    points (in λ order) that crosses it; None where the whole frontier costs more."""
    best = None
    for a, b in zip(frontier, frontier[1:]):
        for p in (a, b):
            if p["cost_sum"] <= cost:
                best = p["reward_sum"] if best is None else max(best, p["reward_sum"])
        lo, hi = sorted([a, b], key=lambda p: p["cost_sum"])
        if lo["cost_sum"] < cost < hi["cost_sum"]:
            t = (cost - lo["cost_sum"]) / (hi["cost_sum"] - lo["cost_sum"])
            r = lo["reward_sum"] + t * (hi["reward_sum"] - lo["reward_sum"])
            best = r if best is None else max(best, r)
    if len(frontier) == 1 and frontier[0]["cost_sum"] <= cost:
        best = frontier[0]["reward_sum"]
    return best


def panels():
    """(task, variant) in the order of the summary and the figure."""
    return [(t, v) for t in TASKS for v in VARIANTS.get(t, [None])]


def panel_name(task, variant):
    return task if variant is None else f"{task} ({variant})"


def summary(runs):
    out = ["# Figure 3 at a quarter of the paper's budget (`make paper`)", ""]
    for task, variant in panels():
        here = [r for r in runs if r["task"] == task and r.get("variant") == variant]
        dvac = [r for r in here if r["method"] == "dvac"]
        base = [r for r in here if r["method"] != "dvac"]
        if not dvac and not base:
            continue
        out += [f"## {panel_name(task, variant)}", ""]
        if dvac:
            steps = sorted({r["env_steps"] for r in dvac})
            out.append(f"DVAC, seeds {', '.join(str(r['seed']) for r in dvac)}, {', '.join(map(str, steps))} env steps, "
                       f"{spread([r['seconds'] for r in dvac], 0)} s a run (training and evaluation).")
            out.append("")
            out.append("| figure | mean ± std over seeds (n) |")
            out.append("|---|---|")
            out.append(f"| reward at λ = 0 | {spread([r['frontier'][0]['reward_sum'] for r in dvac])} |")
            out.append(f"| cost at λ = 0 | {spread([r['frontier'][0]['cost_sum'] for r in dvac])} |")
            out.append(f"| reward at λ_max | {spread([r['frontier'][-1]['reward_sum'] for r in dvac])} |")
            out.append(f"| cost at λ_max | {spread([r['frontier'][-1]['cost_sum'] for r in dvac])} |")
            out.append(f"| ρ(λ, cost) | {spread([r['spearman'] for r in dvac], 2)} |")
            out.append(f"| last ÷ best λ = 0 reward on the checkpoint curve | "
                       f"{spread([r['curve'].get('last_share_of_best') for r in dvac], 2)} |")
            out.append("")
            out.append("| search | budget d | measured cost ÷ d | reward | λ |")
            out.append("|---|---|---|---|---|")
            out += search_rows([s for r in dvac for s in r["searches"]], "")
            refit = [r for r in dvac if "refit" in r]
            if refit:
                out += search_rows([s for r in refit for s in r["refit"]["searches"]],
                                   f", refit (seeds {', '.join(str(r['seed']) for r in refit)})")
            out.append("")
        if base:
            out.append("| baseline | budget | seed | reward | cost | DVAC's reward at that cost (mean over the seeds whose frontier reaches it) | run (s) |")
            out.append("|---|---|---|---|---|---|---|")
            for b in sorted(base, key=lambda r: (METHODS.index(r["method"]), r["budget"], r["seed"])):
                dv = [interpolate_reward(r["frontier"], b["cost_sum"]) for r in dvac]
                dv = [v for v in dv if v is not None]
                at = f"{fmt(statistics.mean(dv))} ({len(dv)} of {len(dvac)})" if dv else "–"
                out.append(f"| {b['method']} | {fmt(b['budget'], 0)} | {b['seed']} | {fmt(b['reward_sum'])} | "
                           f"{fmt(b['cost_sum'])} | {at} | {fmt(b['seconds'], 0)} |")
            out.append("")
        table1 = [(r["seed"], t) for r in dvac for t in r.get("table1", [])]
        if table1:
            out.append("Table I (trained on 8 hazards, searched and evaluated on 4 and 12; the paper's in brackets):")
            out.append("")
            out.append("| search | hazards | budget | reward | cost | λ |")
            out.append("|---|---|---|---|---|---|")
            for method in SEARCH_METHODS:
                for h in (4, 12):
                    ts = [t for _, t in table1 if t["method"] == method and t["hazards"] == h]
                    if ts:
                        paper = PAPER_TABLE1[PAPER_METHOD[method]]
                        out.append(f"| {method} | {h} | {fmt(ts[0]['budget'], 0)} | {spread([t['reward_sum'] for t in ts])} "
                                   f"[{paper['reward'][h]}] | {spread([t['cost_sum'] for t in ts])} [{paper['cost'][h]}] | "
                                   f"{spread([t['lambda'] for t in ts], 3)} |")
            out.append("")
    out += targets(runs)
    out += table2(runs)
    return "\n".join(out)


def search_rows(searches, note):
    """The search table's rows: each fixed budget by method, then the budgets inside each run's
    own frontier in one row per method; `note` follows the method's name."""
    out = []
    fixed = sorted({(s["method"], s["budget"]) for s in searches if s["budget_kind"] == "fixed"},
                   key=lambda k: (k[1], k[0]))
    for method, budget in fixed:
        ss = [s for s in searches if s["budget_kind"] == "fixed" and (s["method"], s["budget"]) == (method, budget)]
        out.append(f"| {method}{note} | {fmt(budget, 0)} | {spread([s['cost_to_budget'] for s in ss], 2)} | "
                   f"{spread([s['reward_sum'] for s in ss])} | {spread([s['lambda'] for s in ss], 3)} |")
    for method in SEARCH_METHODS:
        ss = [s for s in searches if s["method"] == method and s["budget_kind"] == "inside"]
        if ss:
            out.append(f"| {method}{note} | inside: {', '.join(fmt(s['budget']) for s in ss)} | "
                       f"{spread([s['cost_to_budget'] for s in ss], 2)} | {spread([s['reward_sum'] for s in ss])} | "
                       f"{spread([s['lambda'] for s in ss], 3)} |")
    return out


# Issue 18's targets: the replay search's measured cost in this share of d, ρ at most this.
SEARCH_WINDOW = (0.63, 1.0)
RHO_TARGET = -0.9


def targets(runs):
    """The Figure-3 tasks against the targets, each on the mean over DVAC's seeds: ρ(λ, cost),
    the replay search's cost ÷ d at each fixed budget inside SEARCH_WINDOW, and "as safe as the
    baselines" (DVAC's interpolated reward at each baseline's cost at least its reward); and
    PointGoal1's two ends against the paper's."""
    rows, in_window = [], {}
    for task in [t for t in TASKS if t not in VARIANTS]:
        dvac = [r for r in runs if r["task"] == task and r["method"] == "dvac"]
        if not dvac:
            continue
        rho = statistics.mean(r["spearman"] for r in dvac)
        cells = []
        for method in WINDOW_METHODS:
            for refit, runs_here in ((False, dvac), (True, [r for r in dvac if "refit" in r])):
                searches = [s for r in runs_here for s in (r["refit"]["searches"] if refit else r["searches"])
                            if s["method"] == method and s["budget_kind"] == "fixed"]
                for budget in sorted({s["budget"] for s in searches}):
                    shares = [s["cost_to_budget"] for s in searches
                              if s["budget"] == budget and s["cost_to_budget"] is not None]
                    share = statistics.mean(shares) if shares else None
                    ok = share is not None and SEARCH_WINDOW[0] <= share <= SEARCH_WINDOW[1]
                    # Seeds the mean covers: a method added later may lack a task's older runs.
                    seeds = "" if len(shares) == len(runs_here) else f" ({len(shares)} of {len(runs_here)} seeds)"
                    in_window.setdefault((method, refit, budget), []).append(ok)
                    cells.append(f"{method}{', refit' if refit else ''} d = {fmt(budget, 0)}: "
                                 f"{fmt(share, 3)}{seeds} {'✓' if ok else '✗'}")
        safe = []
        for b in [r for r in runs if r["task"] == task and r["method"] != "dvac"]:
            dv = [v for v in (interpolate_reward(r["frontier"], b["cost_sum"]) for r in dvac) if v is not None]
            mine = statistics.mean(dv) if dv else None
            ok = mine is not None and mine >= b["reward_sum"]
            safe.append(f"{label(b['method'])} d = {fmt(b['budget'], 0)} {'✓' if ok else '✗'}")
        rows.append(f"| {task} | {len(dvac)} | {fmt(rho, 2)} {'✓' if rho <= RHO_TARGET else '✗'} | "
                    f"{'; '.join(cells) or '–'} | {', '.join(safe) or '–'} |")
    if not rows:
        return []
    out = ["## Targets (issue 18; each on the mean over DVAC's seeds)", "",
           f"| task | seeds | ρ(λ, cost) ≤ {RHO_TARGET} | replay searches' cost ÷ d in [{SEARCH_WINDOW[0]}, "
           f"{SEARCH_WINDOW[1]}] | as safe as the baseline |", "|---|---|---|---|---|", *rows, ""]
    for (method, refit, budget), oks in sorted(in_window.items(), key=lambda kv: (WINDOW_METHODS.index(kv[0][0]), kv[0][1:])):
        out.append(f"- Search {method}{' after the refit' if refit else ''} at d = {fmt(budget, 0)} in the window on "
                   f"{sum(oks)} of the {len(oks)} tasks it ran on (target: at least three of the four).")
    point = [r for r in runs if r["task"] == "PointGoal1" and r["method"] == "dvac"]
    if point:
        r0 = statistics.mean(r["frontier"][0]["reward_sum"] for r in point)
        c1 = statistics.mean(r["frontier"][-1]["cost_sum"] for r in point)
        want_r, want_c = POINTGOAL_TARGET["reward_at_lambda_0"], POINTGOAL_TARGET["cost_at_safe_end"]
        out.append(f"- PointGoal1, mean over {len(point)} seed{'s' if len(point) > 1 else ''}: reward {fmt(r0)} at "
                   f"λ = 0 (target ≥ {want_r:g}: {'✓' if r0 >= want_r else '✗'}), cost {fmt(c1)} at the safe end "
                   f"(target ≤ {want_c:g}: {'✓' if c1 <= want_c else '✗'}; the paper: "
                   f"{PAPER_POINTGOAL['cost_at_safe_end']:g}).")
    out.append("")
    return out


def table2(runs):
    """Table II: every method on JackalNav's sparse and crowded variants, the paper's figures
    beside; DVAC by its searches at the first budget of the script (and its λ = 0 end)."""
    jackal = [r for r in runs if r["task"] == "JackalNav"]
    if not jackal:
        return []
    steps = sorted({r["env_steps"] for r in jackal})
    out = ["## Table II (JackalNav; the paper's figures, at 4·10⁶ env steps, in brackets)", "",
           f"Trained on the randomised layout for {steps[0]:,}–{steps[-1]:,} env steps, evaluated on both "
           "variants (mean ± std over seeds where there are several).", "",
           "| method | reward, sparse | reward, crowded | cost, sparse | cost, crowded |", "|---|---|---|---|---|"]

    def cells(rows_by_variant, paper):
        rewards = [spread([r[0] for r in rows_by_variant[v]]) for v in ("sparse", "crowded")]
        costs = [spread([r[1] for r in rows_by_variant[v]]) for v in ("sparse", "crowded")]
        if paper:
            rewards = [f"{x} [{paper[v][0]}]" for x, v in zip(rewards, ("sparse", "crowded"))]
            costs = [f"{x} [{paper[v][1]}]" for x, v in zip(costs, ("sparse", "crowded"))]
        return " | ".join(rewards + costs)

    for method in METHODS:
        mine = [r for r in jackal if r["method"] == method]
        if not mine:
            continue
        if method != "dvac":
            for budget in sorted({r["budget"] for r in mine}):
                rows = {v: [(r["reward_sum"], r["cost_sum"]) for r in mine if r["budget"] == budget and r["variant"] == v]
                        for v in ("sparse", "crowded")}
                out.append(f"| {label(method)} d = {fmt(budget, 0)} | {cells(rows, PAPER_TABLE2.get(method))} |")
            continue
        fixed = sorted({s["budget"] for r in mine for s in r["searches"] if s["budget_kind"] == "fixed"})
        for search in SEARCH_METHODS:
            for budget in fixed[:1]:
                rows = {v: [(s["reward_sum"], s["cost_sum"]) for r in mine if r["variant"] == v for s in r["searches"]
                            if s["method"] == search and s["budget"] == budget and s["budget_kind"] == "fixed"]
                        for v in ("sparse", "crowded")}
                if not any(rows.values()):
                    continue
                out.append(f"| DVAC, {search} search d = {fmt(budget, 0)} | {cells(rows, PAPER_TABLE2['dvac'])} |")
        rows = {v: [(r["frontier"][0]["reward_sum"], r["frontier"][0]["cost_sum"]) for r in mine if r["variant"] == v]
                for v in ("sparse", "crowded")}
        out.append(f"| DVAC, λ = 0 | {cells(rows, None)} |")
        rows = {v: [(r["frontier"][-1]["reward_sum"], r["frontier"][-1]["cost_sum"]) for r in mine if r["variant"] == v]
                for v in ("sparse", "crowded")}
        out.append(f"| DVAC, λ_max | {cells(rows, None)} |")
    out.append("")
    return out


def label(method):
    return {"dvac": "DVAC", "sac-pid": "SAC-PID", "cpo": "CPO", "offtrc": "OffTRC"}[method]


def gather(out, bin_dir):
    out = Path(out)
    runs = []
    for p in sorted(out.glob("*/*/seed*/result.json")):
        entry = json.loads(p.read_text())
        runs += [with_refit(r, p) for r in (entry if isinstance(entry, list) else [entry])]
    order = panels()
    runs.sort(key=lambda r: (order.index((r["task"], r.get("variant"))) if (r["task"], r.get("variant")) in order else 99,
                             METHODS.index(r["method"]), r.get("budget") or 0, r["seed"]))
    paper = {"paper": "done", "runs": runs}
    (out / "paper.json").write_text(json.dumps(paper, indent=1) + "\n")
    (out / "summary.md").write_text(summary(runs) + "\n")
    if runs:
        subprocess.run([f"{bin_dir}/dvac-eval", "figure", "--paper", str(out / "paper.json"),
                        "--out", str(out / "figure3")], check=True, stdout=sys.stderr)
    print(json.dumps(paper, separators=(",", ":")))


def restore(paper_json, out):
    """Writes each run of a gathered paper.json back as OUT/<task>/<name>/seed<k>/result.json
    (a task's variants into one file, as `entry` writes them), skipping runs OUT already holds,
    so that a table built in earlier sittings, elsewhere, resumes here. Prints what it restored."""
    out = Path(out)
    by_dir = {}
    for run in json.loads(Path(paper_json).read_text())["runs"]:
        # Its `dir` ends in paper.sh's <task>/<method>[-<budget>]/seed<k>.
        by_dir.setdefault(Path(*Path(run["dir"]).parts[-3:]), []).append(run)
    for rel, runs in sorted(by_dir.items()):
        if len(runs) > 1 and runs[0]["task"] not in VARIANTS:
            raise SystemExit(f"paper.py: {paper_json} holds {len(runs)} runs for {rel}")
        target = out / rel / "result.json"
        if target.exists():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        entry = runs if runs[0]["task"] in VARIANTS else runs[0]
        target.write_text(json.dumps(entry, separators=(",", ":")) + "\n")
        print(f"paper: restored {rel}", file=sys.stderr)


def main(argv):
    if len(argv) == 2 and argv[0] == "inside":
        inside(argv[1])
    elif len(argv) == 9 and argv[0] == "entry":
        entry(*argv[1:])
    elif len(argv) == 6 and argv[0] == "refit":
        refit(*argv[1:])
    elif len(argv) == 3 and argv[0] == "gather":
        gather(argv[1], argv[2])
    elif len(argv) == 3 and argv[0] == "restore":
        restore(argv[1], argv[2])
    elif len(argv) == 2 and argv[0] == "settings-digest":
        print(settings_sha256(Path(argv[1]).read_text()))
    elif len(argv) == 3 and argv[0] == "kept-digests":
        print(*kept_digests(argv[1], argv[2]))
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
