#!/usr/bin/env python3
"""The table of deploy/results/ablations.sh: one JSON object per finished run in OUT.

For each run: the evaluated frontier's ends (reward and cost sums at λ = 0 and at λ_max, over
its episodes), ρ(λ, cost), the search's outcome, the training log's last and best recent
reward sum (the actors' episodes, over a sliding window), α and Q_c at the end, the run's
wall time, and its evaluation curves: every kept checkpoint (`checkpoint-curve.jsonl`) and,
where the run had one, the live curve of `dvac-eval watch` (`eval-curve.jsonl`). Usage: ablations.py OUT > OUT/ablations.json
"""
import json
import sys
from pathlib import Path


def timings(out: Path) -> dict:
    seconds = {}
    path = out / "timings.txt"
    if path.exists():
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) >= 2:
                seconds[parts[0]] = float(parts[1])
    return seconds


def training(log: Path) -> dict:
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    # Before the first finished episode the recent sums are placeholders.
    records = [r for r in records if r.get("episodes", 0) > 0]
    if not records:
        return {}
    last = records[-1]
    best = max(records, key=lambda r: r.get("recent_reward_sum", 0.0))
    return {
        "env_steps": last.get("env_steps"),
        "recent_reward_sum_last": last.get("recent_reward_sum"),
        "recent_cost_sum_last": last.get("recent_cost_sum"),
        "recent_reward_sum_best": best.get("recent_reward_sum"),
        "best_at_env_steps": best.get("env_steps"),
        "alpha_last": last.get("alpha"),
        "qc_mean_last": last.get("qc_mean"),
        "critic_loss_last": last.get("critic_loss"),
    }


def row(out: Path, name: str, seconds: dict) -> dict:
    run = out / name
    entry = {"name": name, "config": str(out / f"{name}.toml"), "seconds": seconds.get(name)}
    frontier_path = run / "eval" / "frontier.json"
    if frontier_path.exists():
        frontier = json.loads(frontier_path.read_text())
        points = sorted(frontier.get("frontier", []), key=lambda p: p["lambda"])
        if points:
            low, high = points[0], points[-1]
            entry.update({
                "lambda_0": {k: low[k] for k in ("lambda", "reward_sum", "cost_sum", "episodes")},
                "lambda_max": {k: high[k] for k in ("lambda", "reward_sum", "cost_sum", "episodes")},
            })
        entry["rho_lambda_cost"] = frontier.get("cost_lambda_spearman")
        search = frontier.get("search") or {}
        entry["search"] = {k: search.get(k) for k in ("budget", "status", "lambda", "cost_sum", "reward_sum")}
    log = run / "progress.jsonl"
    if log.exists():
        entry["training"] = training(log)
    for key, name in [("curve", "checkpoint-curve.jsonl"), ("live_curve", "eval-curve.jsonl")]:
        if (run / name).exists():
            entry[key] = curve(run / name)
    return entry


def curve(path: Path) -> dict:
    """An evaluation curve (`dvac-eval watch` points): per point the reward and cost sums at
    λ = 0 and λ_max; the best λ = 0 reward and the last one's share of it."""
    points = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        d = json.loads(line)
        grid = sorted(d.get("lambdas", []), key=lambda p: p["lambda"])
        if not grid:
            continue
        points.append({
            "env_steps": d.get("env_steps"),
            "reward_lambda_0": grid[0]["reward_sum"],
            "cost_lambda_0": grid[0]["cost_sum"],
            "reward_lambda_max": grid[-1]["reward_sum"],
            "cost_lambda_max": grid[-1]["cost_sum"],
        })
    points.sort(key=lambda p: p["env_steps"] or 0)
    if not points:
        return {"points": []}
    best = max(points, key=lambda p: p["reward_lambda_0"])
    last = points[-1]
    share = last["reward_lambda_0"] / best["reward_lambda_0"] if best["reward_lambda_0"] > 0 else None
    return {
        "best_reward_lambda_0": best["reward_lambda_0"],
        "best_at_env_steps": best["env_steps"],
        "last_reward_lambda_0": last["reward_lambda_0"],
        "last_share_of_best": share,
        "points": points,
    }


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/ablations")
    seconds = timings(out)
    names = sorted(p.stem for p in out.glob("*.json") if p.stem != "ablations")
    for name in names:
        print(json.dumps(row(out, name, seconds)))


if __name__ == "__main__":
    main()
