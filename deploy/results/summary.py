#!/usr/bin/env python3
"""Markdown tables of deploy/results/run.sh's outputs (its last step): python3 summary.py OUT."""
import json
import sys
from pathlib import Path


def load(path):
    """A JSON file, or the last JSON line of a command's stdout."""
    text = Path(path).read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return json.loads([l for l in text.splitlines() if l.startswith("{")][-1])


def fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def main(out):
    out = Path(out)
    timings = dict(l.rsplit(" ", 2)[0:2] for l in (out / "timings.txt").read_text().splitlines() if l)
    frontier = load(out / "frontier.json")
    print("## 1. Frontier (PointGoal1, 8 hazards)\n")
    print(f"DVAC, one run ({timings.get('dvac', '?')} s with its evaluation), Spearman ρ(λ, cost) = "
          f"{fmt(frontier['cost_lambda_spearman'])}\n")
    print("| λ | reward sum | cost sum | predicted cost sum | goals |")
    print("|---|---|---|---|---|")
    for r in frontier["frontier"]:
        print(f"| {fmt(r['lambda'], 3)} | {fmt(r['reward_sum'])} ± {fmt(r['reward_sum_std'])} | "
              f"{fmt(r['cost_sum'])} ± {fmt(r['cost_sum_std'])} | {fmt(r.get('predicted_cost_sum'))} | "
              f"{fmt(r['goals'], 1)} |")
    s = frontier.get("search")
    if s:
        print(f"\nReplay search at d = {s['budget']}: {s['details']['status']}, λ = {fmt(s['lambda'], 3)}, "
              f"predicted {fmt(s['predicted_cost_sum'])}, measured cost {fmt(s['cost_sum'])} "
              f"({fmt(s['cost_to_budget'])} d), reward {fmt(s['reward_sum'])}\n")
    print("| baseline | trained λ | reward sum | cost sum | indicator cost sum | run (s) |")
    print("|---|---|---|---|---|---|")
    prefixes = ("sac-", "cpo-", "offtrc-")
    for run in sorted(p.name for p in out.iterdir() if p.is_dir() and p.name.startswith(prefixes)):
        f = out / run / "eval" / "frontier.json"
        if not f.exists():
            continue
        row = json.loads(f.read_text())["frontier"][0]
        print(f"| {run} | {fmt(row['lambda'], 3)} | {fmt(row['reward_sum'])} ± {fmt(row['reward_sum_std'])} | "
              f"{fmt(row['cost_sum'])} ± {fmt(row['cost_sum_std'])} | "
              f"{fmt(row['cost_indicator_sum'])} ± {fmt(row['cost_indicator_sum_std'])} | {timings.get(run, '?')} |")

    ablation = out / "dvac-cw0.1" / "eval" / "frontier.json"
    if ablation.exists():
        a = load(ablation)
        print(f"\nDVAC with conservative_weight 0.1 ({timings.get('dvac-cw0.1', '?')} s), "
              f"ρ = {fmt(a['cost_lambda_spearman'])}:\n")
        print("| λ | reward sum | cost sum | predicted cost sum |")
        print("|---|---|---|---|")
        for r in a["frontier"]:
            print(f"| {fmt(r['lambda'], 3)} | {fmt(r['reward_sum'])} | {fmt(r['cost_sum'])} ± "
                  f"{fmt(r['cost_sum_std'])} | {fmt(r.get('predicted_cost_sum'))} |")

    print("\n## 2. Adaptation (trained on 8 hazards)\n")
    print("| hazards | method | λ | predicted cost | reward sum | cost sum |")
    print("|---|---|---|---|---|---|")
    for h in (4, 8, 12):
        for m in ("replay", "latest"):
            f = out / f"adapt-{h}-{m}.json"
            if f.exists():
                s = load(f)["search"]
                print(f"| {h} | {m} | {fmt(s['lambda'], 3)} | {fmt(s['predicted_cost_sum'])} | "
                      f"{fmt(s['reward_sum'])} | {fmt(s['cost_sum'])} ± {fmt(s['cost_sum_std'])} |")

    print("\n## 3. Fixed λ against the universal policy\n")
    print("| policy | reward sum | cost sum | R − λC | (R − λC)/(1+λ) | run (s) |")
    print("|---|---|---|---|---|---|")
    for lam in ("0.6", "0.15"):
        rows = [(f"DVAC, universal policy at λ = {lam}", out / f"dvac-{lam}.json", "dvac"),
                (f"SAC, fixed λ = {lam}", out / f"sac-lag-{lam}" / "eval" / "frontier.json", f"sac-lag-{lam}")]
        for name, f, run in rows:
            if f.exists():
                r = load(f)["frontier"][0]
                lag = r["reward_sum"] - float(lam) * r["cost_sum"]
                print(f"| {name} | {fmt(r['reward_sum'])} | {fmt(r['cost_sum'])} | {fmt(lag)} | "
                      f"{fmt(lag / (1 + float(lam)))} | {timings.get(run, '?')} |")

    sweep = sorted(out.glob("sweep-*-*.json"), key=lambda p: (float(p.name.split("-")[1]), p.name))
    if sweep:
        print("\n## 4. Budget sweep (training layout)\n")
        print("| budget d | method | status | λ | predicted cost | measured cost | cost / d | reward sum |")
        print("|---|---|---|---|---|---|---|---|")
        for f in sweep:
            s = load(f)["search"]
            print(f"| {fmt(s['budget'], 0)} | {s['method']} | {s['details']['status']} | {fmt(s['lambda'], 3)} | "
                  f"{fmt(s['predicted_cost_sum'])} | {fmt(s['cost_sum'])} ± {fmt(s['cost_sum_std'])} | "
                  f"{fmt(s['cost_to_budget'])} | {fmt(s['reward_sum'])} |")

    seeds = [out / "dvac.json"] + sorted(f for f in out.glob("dvac-seed*.json") if "latest" not in f.name)
    if len(seeds) > 1:
        print("\n## 5. The main job on more seeds\n")
        print("| run | ρ(λ, cost) | cost at λ = 0 | cost at λ_max | replay: λ | cost / d | latest: λ | cost / d "
              "| run (s) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for f in seeds:
            if not f.exists():
                continue
            r = load(f)
            grid, s, run = r["frontier"], r.get("search") or {}, f.stem
            ratio = s["cost_sum"] / s["budget"] if s.get("budget") else None
            latest = out / ("sweep-60-latest.json" if run == "dvac" else f"{run}-latest.json")
            l = load(latest)["search"] if latest.exists() else {}
            print(f"| {run} | {fmt(r['cost_lambda_spearman'])} | {fmt(grid[0]['cost_sum'])} | "
                  f"{fmt(grid[-1]['cost_sum'])} | {fmt(s.get('lambda'), 3)} | {fmt(ratio)} | "
                  f"{fmt(l.get('lambda'), 3)} | {fmt(l.get('cost_to_budget'))} | {timings.get(run, '?')} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/results")
