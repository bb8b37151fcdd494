"""Ship a run's best policy in the package, with its model card and training curve.

    python benchmarks/ship_policy.py runs/walker-seed0 --name bipedalwalker-v3 \
        --command "td3walker train --preset walker --seed 0 --run-dir runs/walker-seed0"
    python benchmarks/ship_policy.py runs/hardcore-seed0 --name bipedalwalkerhardcore-v3 \
        --command "td3walker train --preset hardcore --seed 0" --select 5

The shipped policy is RUN_DIR/best.safetensors (the best of the run's evaluations). With
``--select K``, the K best evaluated policies (RUN_DIR/eval-policies/) are first played again
on ``--select-episodes`` fresh episodes (seeds 3,000,000 and up) and the best of those is
shipped: with few episodes per evaluation (hardcore: 10), the single best evaluation is
mostly luck. The shipped policy is copied to td3walker/policies/NAME.safetensors and
evaluated on 100 more fresh deterministic episodes of the true reward (seeds 2,000,000 and
up: disjoint from the training env's seed, from the evaluations during training, which use
1,000,000 and up, and from the selection). The run's curve goes to NAME.png, the card to NAME.md.

With ``--average FROM:TO`` the shipped policy is instead the weight average of the policies
the run evaluated from env step FROM to TO (``td3walker average RUN_DIR --from-step FROM
--to-step TO``). A run continued in several parts says so in ``--note``.
"""

from __future__ import annotations

import argparse
import datetime
import shutil
from pathlib import Path

POLICIES = Path(__file__).resolve().parent.parent / "td3walker" / "policies"
CARD_SEED = 2_000_000
SELECT_SEED = 3_000_000


def step_window(text: str) -> tuple[int, int]:
    """argparse type for FROM:TO, a window of env steps with FROM <= TO."""
    try:
        start, end = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FROM:TO env steps, got '{text}'") from None
    if start > end:
        raise argparse.ArgumentTypeError(f"FROM must be <= TO, got '{text}'")
    return start, end


def machines(run: Path) -> str:
    """Where the run trained, from its hosts.csv (a row each time it started or resumed), else this host's."""
    from td3walker.hosts import describe, read_hosts, this_host

    rows = read_hosts(run)
    if not rows:
        return f"not recorded by the run (trained before td3walker kept hosts.csv); card written on {describe(this_host(0))}"
    if len({describe(row) for row in rows}) == 1:  # one machine, however many times the run resumed on it
        return f"{describe(rows[0])} ({len(rows)} part{'s' if len(rows) > 1 else ''}, from {rows[0]['started'][:10]})"
    return "; ".join(f"{describe(row)} from env step {int(row['env_steps'])} ({row['started'][:10]})" for row in rows)


def first_reaching(milestone) -> str:
    """A report milestone (td3walker report) as the card says it."""
    if milestone.env_steps is None:
        return "none"
    return (f"{milestone.env_steps} env steps, {milestone.episodes} episodes, {milestone.wall_seconds:.0f} s "
            f"({milestone.wall_seconds / 3600:.2f} h)")


def main() -> None:
    import td3walker
    from td3walker.evaluate import percent
    from td3walker.errors import TD3WalkerError
    from td3walker.logs import read_run
    from td3walker.outcomes import evaluate_by_outcome, reads
    from td3walker.plots import plot_runs
    from td3walker.policy import eval_policy_path

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--name", required=True, help="file stem, e.g. bipedalwalker-v3")
    parser.add_argument("--command", required=True, help="the exact training command, for the card")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--note", default="", help="extra paragraph for the card")
    parser.add_argument("--select", type=int, default=0, metavar="K",
                        help="re-evaluate the K best evaluated policies and ship the best of them")
    parser.add_argument("--select-episodes", type=int, default=50)
    parser.add_argument("--average", type=step_window, metavar="FROM:TO",
                        help="ship the weight average of the policies evaluated from env step FROM to TO")
    parser.add_argument("--out-dir", type=Path, default=POLICIES,
                        help="where the policy, card and curve go (default: the package's policies)")
    args = parser.parse_args()

    if args.select < 0 or args.select_episodes < 1 or args.episodes < 1:
        parser.error("--select must be >= 0, --select-episodes and --episodes >= 1")
    if args.average and args.select:
        parser.error("--average and --select choose the policy in two different ways: give one")
    window = args.average
    run = args.run_dir
    try:
        episodes, evals = read_run(run)
        machine = machines(run)  # read first: a bad hosts.csv stops the script before its evaluations
    except TD3WalkerError as exc:
        parser.error(str(exc))
    chosen = run / "best.safetensors"
    selection = ""
    if args.select:
        ranked = sorted(evals, key=lambda row: row["mean"], reverse=True)[:args.select]
        scores = []
        for row in ranked:
            path = eval_policy_path(run, int(row['env_steps']))
            if not path.exists():
                parser.error(f"--select: {path} is missing (runs keep every evaluated policy in eval-policies/)")
            again = td3walker.evaluate(path, episodes=args.select_episodes, seed=SELECT_SEED)
            scores.append((again.mean, path, row))
            print(f"{path.name}: {row['mean']:.1f} in training, {again.mean:.1f} +- {again.std:.1f} "
                  f"on {args.select_episodes} fresh episodes", flush=True)
        _, chosen, _ = max(scores, key=lambda item: item[0])
        selection = ("\n- chosen among the run's {k} best evaluations by {n} more episodes each (seeds {s} and up):\n"
                     .format(k=args.select, n=args.select_episodes, s=SELECT_SEED)
                     + "\n".join(f"  {row['env_steps']:.0f} steps: {row['mean']:.1f} in training, {mean:.1f} here"
                                  for mean, _, row in scores))
    folder = args.out_dir
    folder.mkdir(parents=True, exist_ok=True)
    if window:
        averaged = td3walker.average(run, *window)
        chosen = averaged.save(folder / f"{args.name}.safetensors")
    policy = td3walker.load_policy(chosen)
    at = next((row for row in evals if row["env_steps"] == policy.metadata.get("steps_trained")), None)
    if at is None:
        parser.error(f"{chosen}: its step ({policy.metadata.get('steps_trained')}) is not in {run / 'evaluations.csv'}")
    if reads(policy.env_id):  # a task whose outcomes td3walker reads: how its episodes ended
        result, outcomes = evaluate_by_outcome(policy, policy.env_id, args.episodes, CARD_SEED)
        by_outcome = "\n".join(f"| {row.outcome} | {row.episodes} | {percent(row.share)} | "
                               f"{'-' if row.mean_return is None else f'{row.mean_return:.1f}'} | "
                               f"{'-' if row.mean_length is None else f'{row.mean_length:.0f}'} |" for row in outcomes)
        by_outcome = ("How the episodes ended:\n\n| outcome | episodes | share | mean return | mean length |\n"
                      "|---|---|---|---|---|\n" + by_outcome + "\n\n")
        flag = " --by-outcome"
    else:
        result, by_outcome, flag = td3walker.evaluate(policy, policy.env_id, args.episodes, CARD_SEED), "", ""
    one = {"falls": "fall", "goals": "goal", "crashes": "crash", "landings": "landing"}
    failures, successes = (one[name] for name in result.outcome_names or ("falls", "goals"))

    if window:
        steps = policy.metadata["averaged_steps"]
        this = (f"the weight average of the {len(steps)} policies the run evaluated from {min(steps)} to "
                f"{max(steps)} env steps\n  (`td3walker average {run} --from-step {window[0]} --to-step {window[1]}`); "
                f"the last of them was evaluated after {int(at['episodes'])} episodes\n  and {int(at['env_steps'])} env steps "
                f"({at['wall_seconds'] / 3600:.2f} h wall)")
    else:
        shutil.copy2(chosen, folder / f"{args.name}.safetensors")
        this = (f"evaluated during training after {int(at['episodes'])} episodes and {int(at['env_steps'])} env steps\n"
                f"  ({at['wall_seconds'] / 3600:.2f} h wall), scoring {at['mean']:.1f} on that "
                f"{int(policy.metadata.get('eval_episodes', 0))}-episode evaluation{selection}")
    plot_runs([run], folder / f"{args.name}.png", labels=[args.name], title=f"{policy.env_id}: training of the shipped policy")
    last = episodes[-1]
    final = td3walker.load_policy(run / "policy.safetensors").metadata
    firsts = "\n".join(f"- first evaluation >= {m.threshold:g}: " + first_reaching(m)
                       for m in td3walker.report(run).milestones)
    card = f"""# {args.name}: TD3 policy for {policy.env_id}

Deterministic actor (numpy) trained by td3walker. Load it with
`td3walker.load_policy("{policy.env_id}")`, watch it with `td3walker demo --env {policy.env_id}`.

## Evaluation

{args.episodes} deterministic episodes of the unmodified env (true reward), seeds {CARD_SEED}-{CARD_SEED + args.episodes - 1}
(disjoint from the training seed and from the evaluations during training):

| mean +- std | min | max | {failures} rate | {successes} rate | mean length |
|---|---|---|---|---|---|
| {result.mean:.1f} +- {result.std:.1f} | {result.min:.1f} | {result.max:.1f} | {percent(result.fall_rate)} | {percent(result.goal_rate)} | {result.mean_length:.0f} |

{by_outcome}Reproduce: `td3walker evaluate {policy.env_id} --episodes {args.episodes} --seed {CARD_SEED}{flag}`

## Training

- command: `{args.command}`
- preset `{policy.metadata.get('preset')}`, seed {policy.metadata.get('seed')}, network width {policy.layers[0]['w'].shape[1]}
- this policy: {this}
- whole run: {final['steps_trained']} env steps, {final['episodes_trained']} episodes (the last one ended at
  {last['wall_seconds'] / 3600:.2f} h wall)
{firsts}
- machine: {machine}; card written {datetime.date.today()}

{args.note}

![training curve]({args.name}.png)
"""
    (folder / f"{args.name}.md").write_text(card)
    print(card)


if __name__ == "__main__":
    main()
