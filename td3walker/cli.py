"""The ``td3walker`` command: parses arguments and calls the public API, nothing more."""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

from td3walker.errors import TD3WalkerError, install_extra

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
PACKAGE = Path(__file__).resolve().parent  # a warning raised from here on is td3walker's own
DEMO_ENV = "BipedalWalker-v3"  # what `td3walker demo` plays when told nothing
ENDED = {"falls": "fell", "goals": "reached the goal", "crashes": "crashed", "landings": "landed"}  # the demo's words
# the flag that gives each argument of the Python API, to name it in an error
FLAGS = {"run_dir": "--run-dir", "resume": "--resume", "total_steps": "--steps", "episodes": "--episodes",
         "from_step": "--from-step", "to_step": "--to-step", "out": "--out", "env_id": "--env", "seed": "--seed",
         "onnx": "--onnx", "address": "--address"}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (and exit code 2)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _int_at_least(minimum: int):
    """An argparse type: an integer >= minimum, with a message that says so."""
    rule = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {rule}, got '{text}'") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {rule}, got {value}")
        return value

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)
SECONDS_PER = {"s": 1, "m": 60, "h": 3600}


def _duration(text: str) -> int:
    """An argparse type: a duration such as 7200, 90m or 2h, in whole seconds (at least one)."""
    number, unit = (text[:-1], text[-1]) if text[-1:] in SECONDS_PER else (text, "s")
    try:
        seconds = round(float(number) * SECONDS_PER[unit])
    except (ValueError, OverflowError):  # not a number, nan or inf
        seconds = None
    if seconds is None or not seconds >= 1:
        raise argparse.ArgumentTypeError(f"expected a duration of at least 1 s, such as 7200, 90m or 2h, got '{text}'")
    return seconds


def _add_train(sub) -> None:
    train = sub.add_parser("train", help="train a policy", description="Train TD3. Settings apply in order: "
                           "--preset, then --config, then each --set, then --seed/--steps/--eval-every/--time-limit.")
    train.add_argument("--preset", help="preset name (default: walker, or with --env the task's own preset, else "
                       "td3: plain TD3; see `td3walker presets`)")
    train.add_argument("--env", metavar="ID", help="the gymnasium task, short for --set env.id=ID (any Box task; "
                       "its own preset unless --preset says another)")
    train.add_argument("--config", metavar="FILE.toml", help="TOML file merged over the preset")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override one setting, e.g. --set algorithm.tau=0.01 (repeatable)")
    train.add_argument("--seed", type=_non_negative_int, help="training seed (training.seed)")
    train.add_argument("--steps", type=_positive_int, help="env steps to train (training.total_steps)")
    train.add_argument("--eval-every", type=_non_negative_int, metavar="N",
                       help="evaluate every N env steps; 0 turns evaluation off (training.eval_every)")
    train.add_argument("--time-limit", type=_duration, metavar="DURATION",
                       help="also end the run once its clock passes DURATION (7200, 90m, 2h), as at the end of its "
                       "budget (training.time_limit)")
    train.add_argument("--run-dir", metavar="DIR", help="where the run is written (default: runs/NAME-seedS-TIME)")
    train.add_argument("--resume", metavar="RUN_DIR",
                       help="continue this run from its last checkpoint (only --steps may change it); "
                       "with --run-dir, continue it there instead, where --config, --set, --steps, "
                       "--eval-every and --time-limit may change its settings (a branch; RUN_DIR is left as it is)")
    train.add_argument("--restart", metavar="RUN_DIR",
                       help="start again, from its config.toml, a run stopped before its first checkpoint")
    train.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_evaluate(sub) -> None:
    evaluate = sub.add_parser("evaluate", help="evaluate a policy on the true reward",
                              description="Deterministic evaluation on the unmodified env and its true reward.")
    evaluate.add_argument("policy", metavar="POLICY",
                          help="policy file (.safetensors), run directory, or an env id to use its shipped policy")
    evaluate.add_argument("--env", metavar="ID", help="gymnasium env id (default: the policy's own)")
    evaluate.add_argument("--episodes", type=_positive_int, default=10, help="episodes (default: 10)")
    evaluate.add_argument("--seed", type=_non_negative_int, default=0,
                          help="episode i is reset with seed SEED+i (default: 0)")
    evaluate.add_argument("--json", action="store_true", help="print the result as one JSON object")
    evaluate.add_argument("--video", metavar="FILE", help="also record the first episode (.mp4 or .gif)")
    evaluate.add_argument("--by-outcome", action="store_true",
                          help="also say how the episodes ended, with the mean return and length of each: a walker's "
                          "goal, time limit or fall (on hardcore: at a stump, stairs, a pit or on open ground), a "
                          "lander's landing, time limit or crash (on its hull, or off the screen)")


def _add_compare(sub) -> None:
    compare = sub.add_parser("compare", help="play several policies on the same episodes",
                             description="Play every policy on the same fresh episodes (episode i reset with seed "
                             "SEED+i) and give each one's paired difference to the first, with its standard error.")
    compare.add_argument("policies", nargs="+", metavar="POLICY",
                         help="policy file, run directory, env id (its shipped policy), RUN_DIR@FROM:TO "
                         "(the average of the policies the run evaluated from env step FROM to TO), or A+B+... "
                         "(the mean action of those policies: an ensemble)")
    compare.add_argument("--env", metavar="ID", help="gymnasium env id (default: the first policy's own)")
    compare.add_argument("--episodes", type=_positive_int, default=100, help="episodes (default: 100)")
    compare.add_argument("--seed", type=_non_negative_int, default=0, help="the first episode's seed (default: 0)")
    compare.add_argument("--json", action="store_true", help="print one JSON object per policy")


def _add_report(sub) -> None:
    report = sub.add_parser("report", help="when runs first reached a score, and how well they held it",
                            description="Per run: env steps, episodes and wall time to the first evaluation >= each "
                            "threshold, the share of later evaluations >= it and the worst of them; best and final.")
    report.add_argument("runs", nargs="+", metavar="RUN_DIR")
    report.add_argument("--threshold", type=float, action="append", metavar="X",
                        help="score that counts as reached (repeatable; default on the walkers: 250, 280, 300; "
                        "on the lander: 200, 250, 280)")
    report.add_argument("--snapshots", action="store_true",
                        help="also play the runs' snapshots (training.snapshot_every) on their own evaluation episodes")
    report.add_argument("--window", type=_window, action="append", default=[], metavar="AFTER:UNTIL",
                        help="also the evaluations' mean score and fall rate and the training episodes' fall share "
                        "over env steps after AFTER up to UNTIL, e.g. 300k:600k, or 1.5M: to the end (repeatable)")
    report.add_argument("--markdown", action="store_true", help="a markdown table")


def _window(text: str) -> tuple[int, int | None]:
    from td3walker.reports import parse_window

    try:
        return parse_window(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not AFTER:UNTIL in env steps with AFTER < UNTIL "
                                         "(e.g. 300k:600k, or 1.5M: to the end)") from None


def _add_demo(sub) -> None:
    demo = sub.add_parser("demo", help="watch a shipped policy walk",
                          description="Play the shipped policy for one episode and write a video of it.")
    demo.add_argument("--env", metavar="ID", help="BipedalWalker-v3, BipedalWalkerHardcore-v3 or LunarLanderContinuous-v3 "
                      "(default: the --policy's own env, else BipedalWalker-v3)")
    demo.add_argument("--policy", metavar="POLICY", help="play this policy file or run directory instead")
    demo.add_argument("--out", metavar="FILE", help="video file, .mp4 or .gif (default: ENV-demo.mp4)")
    demo.add_argument("--seed", type=_non_negative_int, default=0, help="episode seed (default: 0)")


def _add_plot(sub) -> None:
    plot = sub.add_parser("plot", help="plot learning curves of runs",
                          description="Each training episode's return (on the true reward), its moving average "
                          "and the evaluations.")
    plot.add_argument("runs", nargs="+", metavar="RUN_DIR")
    plot.add_argument("--out", default="learning-curve.png", metavar="FILE.png", help="default: learning-curve.png")
    plot.add_argument("--x", choices=["episode", "env_steps"], default="episode", help="x axis (default: episode)")
    plot.add_argument("--window", type=_positive_int, default=100, help="moving-average window (default: 100)")
    plot.add_argument("--title", help="plot title")


def _add_average(sub) -> None:
    average = sub.add_parser("average", help="average the policies a run evaluated",
                             description="Write the weight average of the policies RUN_DIR evaluated during training "
                             "(RUN_DIR/eval-policies/) from --from-step to --to-step: stochastic weight averaging.")
    average.add_argument("run_dir", metavar="RUN_DIR")
    average.add_argument("--from-step", type=_non_negative_int, default=0, metavar="N",
                         help="first env step to include (default: 0)")
    average.add_argument("--to-step", type=_non_negative_int, metavar="M", help="last env step to include (default: the last)")
    average.add_argument("--out", metavar="FILE", help="policy file to write (default: "
                         "RUN_DIR/average-FROM-TO.safetensors, the first and last steps averaged)")


def _add_export(sub) -> None:
    export = sub.add_parser("export", help="write a policy as an ONNX model",
                            description="Write the policy's actor as an ONNX model: input 'obs' (n, obs_dim) "
                            "float32, output 'action' (n, act_dim) within the action bounds (needs the onnx extra).")
    export.add_argument("policy", metavar="POLICY", help="policy file, run directory, or an env id (its shipped policy)")
    export.add_argument("--onnx", required=True, metavar="FILE.onnx", help="the model file to write")


def _add_sweep(sub) -> None:
    sweep = sub.add_parser("sweep", help="train variants x seeds on Ray (and `td3walker sweep report DIR`)",
                           description="Train every (variant, seed) of a sweep file as a Ray task, each into "
                           "OUT/VARIANT-seedS. Runs already trained are kept and stopped ones resumed, so the same "
                           "command finishes an interrupted sweep. Then: td3walker sweep report OUT.")
    _add_ray_options(sweep, "the sweep file (see benchmarks/sweeps/)",
                     "where the runs go (default: runs/sweeps/NAME, NAME the file's stem)", "runs",
                     "no progress bar, only a line per run")


def _add_ray_options(parser, file_help: str, out_help: str, jobs: str, quiet_help: str) -> None:
    """What sweep and tune both take: the file, --out, --address, --jobs and --quiet."""
    parser.add_argument("file", metavar="FILE.toml", help=file_help)
    parser.add_argument("--out", metavar="DIR", help=out_help)
    parser.add_argument("--address", metavar="ADDR", help="a Ray cluster's head, started with `ray start --head` "
                        "(default: Ray on this machine alone)")
    parser.add_argument("--jobs", type=_positive_int, metavar="N", help=f"{jobs} at once (default: one per CPU)")
    parser.add_argument("--quiet", action="store_true", help=quiet_help)


def _add_sweep_report(sub) -> None:
    report = sub.add_parser("sweep-report", prog="td3walker sweep report",
                            description="Per variant and per run of a sweep's directory (runs named VARIANT-seedS): "
                            "env steps, episodes and wall time to the first evaluation >= the threshold, how many "
                            "seeds got there, best and final evaluations, and the share of later ones >= it.")
    report.add_argument("folder", metavar="DIR", help="the sweep's --out (or any folder of VARIANT-seedS runs)")
    report.add_argument("--threshold", type=float, metavar="X",
                        help="the score that counts as solved (default: the sweep file's, else the task's: "
                        "300 on the walkers, 200 on the lander)")
    report.add_argument("--variants", nargs="+", metavar="NAME", help="only these variants, in this order")
    report.add_argument("--markdown", action="store_true", help="markdown tables")
    report.add_argument("--plot", metavar="FILE.png", help="also plot the curves, a band over each variant's seeds")


def _add_tune(sub) -> None:
    tune = sub.add_parser("tune", help="search settings with Optuna on Ray Tune, then train the best on every seed",
                          description="Search the ranges of a tune file's [search] with Optuna's sampler through Ray "
                          "Tune, each trial a run on the file's first seed, the poor ones stopped early (ASHA); then "
                          "train the best settings and the preset as it is on every seed (a sweep, OUT/confirm) and "
                          "report both. Stopped, the same command goes on.")
    _add_ray_options(tune, "the tune file (see benchmarks/sweeps/tune-*.toml)",
                     "where the trials go (default: runs/tune/NAME, NAME the file's stem)", "trials",
                     "no progress bar while the best settings are confirmed")


def _add_presets(sub) -> None:
    sub.add_parser("presets", help="list the presets", description="List the shipped presets.")


def build_parser() -> argparse.ArgumentParser:
    from td3walker import __version__

    parser = _Parser(prog="td3walker", description="TD3 for BipedalWalker: train, evaluate, watch.")
    parser.add_argument("--version", action="version", version=f"td3walker {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    _add_train(sub)
    _add_evaluate(sub)
    _add_compare(sub)
    _add_report(sub)
    _add_demo(sub)
    _add_plot(sub)
    _add_average(sub)
    _add_export(sub)
    _add_sweep(sub)
    _add_sweep_report(sub)
    _add_tune(sub)
    _add_presets(sub)
    return parser


def cmd_train(args) -> int:
    from td3walker.api import branch, restart, resume, train
    from td3walker.config import parse_override

    if args.restart:
        given = [flag for flag, value in (("--resume", args.resume), ("--preset", args.preset), ("--env", args.env),
                                          ("--config", args.config),
                                          ("--set", args.overrides), ("--seed", args.seed), ("--steps", args.steps),
                                          ("--eval-every", args.eval_every), ("--time-limit", args.time_limit),
                                          ("--run-dir", args.run_dir))
                 if value not in (None, [])]
        if given:
            raise TD3WalkerError(f"--restart starts a run again as it was configured; drop {', '.join(given)}")
        return _report(restart(args.restart, progress=not args.quiet))
    if args.resume:
        # a run keeps its preset and seed; a branch (--run-dir NEW_DIR) may change the rest
        fixed = [flag for flag, value in (("--preset", args.preset), ("--env", args.env), ("--seed", args.seed))
                 if value is not None]
        branchable = [flag for flag, value in (("--config", args.config), ("--set", args.overrides),
                                               ("--eval-every", args.eval_every), ("--time-limit", args.time_limit))
                      if value not in (None, [])]
        if args.run_dir and fixed:
            raise TD3WalkerError(f"--resume with --run-dir branches a run, which keeps its preset and seed; "
                                 f"drop {', '.join(fixed)}")
        if args.run_dir:
            changes = [parse_override(text) for text in args.overrides]
            changes += [(key, value) for key, value in (("training.total_steps", args.steps),
                                                        ("training.eval_every", args.eval_every),
                                                        ("training.time_limit", args.time_limit)) if value is not None]
            return _report(branch(args.resume, args.run_dir, dict(changes), args.config, progress=not args.quiet))
        if fixed:
            raise TD3WalkerError(f"--resume continues a run as it was configured; drop {', '.join(fixed + branchable)}")
        if branchable:
            raise TD3WalkerError(f"--resume continues a run as it was configured; drop {', '.join(branchable)}, "
                                 f"or add --run-dir NEW_DIR to branch it with these settings")
        return _report(resume(args.resume, args.steps, progress=not args.quiet))
    return _report(train(train_config(args), args.run_dir, progress=not args.quiet))


def train_config(args) -> "TD3Config":
    """A new run's config from `train`'s arguments: preset, --config, each --set, then the flags."""
    from td3walker.config import DEFAULT_PRESET, GENERIC_PRESET, TASK_PRESETS, TD3Config, parse_override

    if args.env is not None and args.preset is None:  # the task's own preset, else plain TD3
        config = TD3Config.preset(TASK_PRESETS.get(args.env, GENERIC_PRESET))
    else:
        config = TD3Config.preset(args.preset or DEFAULT_PRESET)
    if args.env is not None:
        config = config.override("env.id", args.env)
    if args.config:
        config = TD3Config.from_toml(args.config, base=config)
    flags = (("training.seed", args.seed), ("training.total_steps", args.steps),
             ("training.eval_every", args.eval_every), ("training.time_limit", args.time_limit))
    return config.overrides([parse_override(text) for text in args.overrides]
                            + [(key, value) for key, value in flags if value is not None])


def _report(result) -> int:
    best = f"{result.best_eval:.1f}" if result.best_eval is not None else "none"
    ended = "interrupted" if result.interrupted else "finished at its time limit" if result.timed_out else "finished"
    print(f"{ended}: {result.env_steps} env steps, "
          f"{result.episodes} episodes, {result.updates} updates in {result.wall_seconds:.0f} s; best eval {best}")
    if result.learning_steps_per_second:
        print(f"throughput while learning: {result.learning_steps_per_second:.0f} env steps/s")
    from td3walker.api import run_policy

    chosen = run_policy(result.run_dir)  # what `td3walker evaluate RUN_DIR` plays
    print(f"run directory: {result.run_dir}  (policy: {chosen.name if chosen else 'none yet'}, "
          f"checkpoint: checkpoint.safetensors)")
    return EXIT_INTERRUPTED if result.interrupted else 0


def cmd_evaluate(args) -> int:
    from td3walker.api import evaluate, load_policy, policy_path
    from td3walker.evaluate import percent

    path = policy_path(args.policy)
    policy = load_policy(path)
    if args.by_outcome:
        if args.video:
            raise TD3WalkerError("--by-outcome and --video: one at a time")
        from td3walker.outcomes import evaluate_by_outcome

        result, outcomes = evaluate_by_outcome(policy, args.env or policy.env_id, args.episodes, args.seed)
    else:
        result, outcomes = evaluate(policy, args.env, args.episodes, args.seed, video=args.video), None
    if args.video:
        print(f"video of episode 1: {args.video}", file=sys.stderr)
    if args.json:
        by_outcome = {} if outcomes is None else {"by_outcome": [row.__dict__ for row in outcomes]}
        print(json.dumps(dict(result.summary(), policy=str(path), **by_outcome)))
        return 0
    print(f"{path}  on {result.env_id}, {result.episodes} episodes (seeds {args.seed}..{args.seed + result.episodes - 1})")
    print(f"  return  mean {result.mean:.1f}  std {result.std:.1f}  min {result.min:.1f}  max {result.max:.1f}")
    print(f"  {_outcome_rates(result)}mean length {result.mean_length:.0f}")
    if outcomes is not None:
        width = max(len(row.outcome) for row in outcomes) + 2
        print(f"\n  {'outcome':<{width}}{'episodes':>8}{'share':>7}{'mean return':>13}{'mean length':>13}")
        for row in outcomes:
            mean = "-" if row.mean_return is None else f"{row.mean_return:.1f}"
            length = "-" if row.mean_length is None else f"{row.mean_length:.0f}"
            print(f"  {row.outcome:<{width}}{row.episodes:>8}{percent(row.share):>7}{mean:>13}{length:>13}")
    return 0


def _outcome_rates(result) -> str:
    """'falls 7%  goals 93%  ' (a lander's crashes and landings), or nothing on a task without them."""
    from td3walker.evaluate import percent

    if result.outcome_names is None:
        return ""
    failures, successes = result.outcome_names
    return f"{failures} {percent(result.fall_rate)}  {successes} {percent(result.goal_rate)}  "


def cmd_export(args) -> int:
    from td3walker.api import export_onnx, load_policy, policy_path

    path = policy_path(args.policy)
    out = export_onnx(load_policy(path), args.onnx)
    print(f"ONNX model of {path}: {out}  (input 'obs' (n, obs_dim) float32, output 'action' (n, act_dim))")
    return 0


def cmd_compare(args) -> int:
    from td3walker.api import compare
    from td3walker.evaluate import percent

    compared = compare(args.policies, args.env, args.episodes, args.seed)
    if args.json:
        for row in compared:
            print(json.dumps(row.summary()))
        return 0
    first = compared[0].result
    print(f"{first.env_id}, {first.episodes} episodes (seeds {args.seed}..{args.seed + first.episodes - 1}), "
          f"each policy on the same ones")
    width = max(len(row.name) for row in compared)
    names = first.outcome_names  # falls and goals, a lander's crashes and landings, or none
    head = "" if names is None else "".join(f"{name:>9}  " for name in names)
    print(f"{'policy':<{width}}  {'mean +- std':>15}  {'min':>7}  {head}minus the first (paired)")
    for row in compared:
        r = row.result
        paired = "-" if row.difference is None else \
            f"{row.difference:+.1f}" + ("" if row.stderr is None else f" +- {row.stderr:.1f}")
        rates = "" if names is None else f"{percent(r.fall_rate):>9}  {percent(r.goal_rate):>9}  "
        print(f"{row.name:<{width}}  {f'{r.mean:.1f} +- {r.std:.1f}':>15}  {r.min:>7.1f}  {rates}{paired}")
    return 0


def cmd_report(args) -> int:
    from td3walker.api import report
    from td3walker.reports import render

    print(render([report(run, args.threshold, args.snapshots, args.window) for run in args.runs], args.markdown))
    return 0


def cmd_demo(args) -> int:
    import time

    from td3walker.api import SHIPPED_POLICIES, evaluate, load_policy, policy_path

    if args.policy is None and args.env is not None and args.env not in SHIPPED_POLICIES:
        raise TD3WalkerError(f"--env {args.env}: no shipped policy for it (shipped: {', '.join(SHIPPED_POLICIES)}); "
                             f"give one with --policy")
    path = policy_path(args.policy or args.env or DEMO_ENV)
    policy = load_policy(path)
    env_id = args.env or policy.env_id or DEMO_ENV
    out = args.out or f"{env_id.lower()}-demo.mp4"
    start = time.perf_counter()
    result = evaluate(policy, env_id, episodes=1, seed=args.seed, video=out)
    names = result.outcome_names or ("", "")
    outcome = ENDED[names[1]] if result.goal_rate else ENDED[names[0]] if result.fall_rate else "ran out of time"
    print(f"{env_id}, seed {args.seed}: return {result.mean:.1f} in {result.mean_length:.0f} steps, {outcome}")
    print(f"video: {out}  ({time.perf_counter() - start:.1f} s to play and record; policy {path})")
    return 0


def cmd_plot(args) -> int:
    from td3walker.plots import plot_runs, run_dirs_to_plot

    runs, skipped = run_dirs_to_plot(args.runs)
    for path in skipped:
        print(f"td3walker: skipping {path}: not a run directory (no episodes.csv)", file=sys.stderr)
    out = plot_runs(runs, args.out, x_axis=args.x, window=args.window, title=args.title)
    print(f"plot: {out}")
    return 0


def cmd_average(args) -> int:
    from pathlib import Path

    from td3walker.api import average

    if args.to_step is not None and args.to_step < args.from_step:
        raise TD3WalkerError(f"--to-step {args.to_step} is before --from-step {args.from_step}")
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix != ".safetensors":
        raise TD3WalkerError(f"--out must be a .safetensors file, got '{out.name}'")
    if out is not None and not out.parent.is_dir():
        raise TD3WalkerError(f"--out {out}: no folder {out.parent}")
    policy = average(args.run_dir, args.from_step, args.to_step)
    steps = policy.metadata["averaged_steps"]
    # by default never the run's own average.safetensors, which training keeps up to date
    out = out or Path(args.run_dir) / f"average-{min(steps)}-{max(steps)}.safetensors"
    try:
        policy.save(out)
    except OSError as exc:
        raise TD3WalkerError(f"--out {out}: cannot write it ({exc.strerror or exc})") from None
    print(f"averaged {len(steps)} policies of {args.run_dir} (env steps {min(steps)} to {max(steps)}): {out}")
    print(f"evaluate it: td3walker evaluate {out} --episodes 100")
    return 0


def cmd_sweep(args) -> int:
    from pathlib import Path

    from td3walker.sweep_file import load_sweep

    sweep = load_sweep(args.file)
    return _sweep_and_say(sweep, args.out or Path("runs") / "sweeps" / sweep.name, args)


def _sweep_and_say(sweep, out, args) -> int:
    """Run a sweep; name its failed runs; its exit code."""
    from td3walker.sweep import run_sweep

    outcome = run_sweep(sweep, out, args.address, args.jobs, progress=not args.quiet)
    for name, message in outcome.failed.items():
        print(f"td3walker: {name} failed: {message}", file=sys.stderr)
    if outcome.interrupted:
        return EXIT_INTERRUPTED
    print(f"sweep {sweep.name}: {len(outcome.finished)} runs trained, {len(outcome.failed)} failed; "
          f"table: td3walker sweep report {outcome.out}")
    return 1 if outcome.failed else 0


def cmd_tune(args) -> int:
    from pathlib import Path

    from td3walker.sweep_report import render, sweep_report
    from td3walker.tune_file import load_tune

    spec = load_tune(args.file)  # checked whole before Ray starts
    try:
        from td3walker.tune import CONFIRM, render_trials, run_tune
    except ImportError as exc:
        raise TD3WalkerError(f"td3walker tune runs on Ray Tune and Optuna ({exc.name} is not installed): "
                             f"{install_extra('sweep')}") from None
    out = Path(args.out or Path("runs") / "tune" / spec.name)
    outcome = run_tune(spec, out, args.address, args.jobs)
    print(render_trials(outcome, spec))
    if outcome.interrupted:
        print("td3walker: tune interrupted; run the same command to go on", file=sys.stderr)
        return EXIT_INTERRUPTED
    if outcome.best is None:
        print("td3walker: no trial reported an evaluation: nothing to confirm", file=sys.stderr)
        return 1
    best = outcome.best
    note = (f"The best settings of `td3walker tune {args.file}` (trial {best.trial_id}: mean evaluation {best.score:.1f} "
            f"over {best.env_steps:,} env steps on seed {spec.seeds[0]}),\nbeside the preset as it is, on every seed.")
    text, sweep = spec.confirm_sweep(best.params, note)
    try:
        (outcome.out / f"{CONFIRM}.toml").write_text(text)
    except OSError as exc:
        raise TD3WalkerError(f"--out {outcome.out}: cannot write it ({exc.strerror or exc})") from None
    print(f"\nbest: {', '.join(f'{k} = {v!r}' for k, v in best.params.items())}; confirming it on seeds "
          f"{', '.join(map(str, spec.seeds))}: {outcome.out / (CONFIRM + '.toml')}")
    code = _sweep_and_say(sweep, outcome.out / CONFIRM, args)
    if code == 0:
        print()
        print(render(*sweep_report(outcome.out / CONFIRM), per_run=False))
    return code


def cmd_sweep_report(args) -> int:
    from td3walker.sweep_report import plot_sweep, render, sweep_report

    variants, runs = sweep_report(args.folder, args.threshold, args.variants)
    print(render(variants, runs, args.markdown))
    if args.plot:
        print(f"\nplot: {plot_sweep(variants, runs, args.plot, title=args.folder)}")
    return 0


def cmd_presets(args) -> int:
    from td3walker.config import DEFAULT_PRESET, AlgorithmConfig, TD3Config, preset_names

    print(f"{'preset':<18}{'env':<28}{'width':>6}{'steps':>11}  on top of TD3")
    for name in preset_names():
        c = TD3Config.preset(name)
        tricks = []
        if c.env.fall_reward != -100.0:
            tricks.append(f"fall reward {c.env.fall_reward:g}")
        if c.env.terminal_on_fall_only:
            tricks.append("terminal on fall only")
        if c.env.timeout_terminal:
            tricks.append("time-out terminal")
        if c.algorithm.gamma != AlgorithmConfig.gamma:  # the reference TD3's discount
            tricks.append(f"discount {c.algorithm.gamma:g}")
        if c.algorithm.tau != AlgorithmConfig.tau:
            tricks.append(f"target rate {c.algorithm.tau:g}")
        if c.noise.schedule != "constant":
            over = f" over the {c.noise.decay_steps:,} steps after learning starts" if c.noise.schedule == "linear" else ""
            tricks.append(f"{c.noise.schedule} noise {c.noise.sigma:g}->{c.noise.sigma_final:g}{over}")
        if c.algorithm.critic_layer_norm:
            tricks.append("layer-normed critics")
        if c.algorithm.actor_layer_norm:
            tricks.append("layer-normed actor")
        if c.algorithm.batch_size != AlgorithmConfig.batch_size:
            tricks.append(f"batches of {c.algorithm.batch_size}")
        if c.algorithm.updates_per_step != AlgorithmConfig.updates_per_step:
            tricks.append(f"{c.algorithm.updates_per_step:g} updates per env step")
        if c.training.average_from:
            tricks.append(f"weight average of the policies from {c.training.average_from:,} steps")
        if c.training.policy_ema_steps:
            tricks.append(f"moving average of the actor over {c.training.policy_ema_steps:,} steps")
        shown = f"{name} *" if name == DEFAULT_PRESET else name
        print(f"{shown:<18}{c.env.id:<28}{c.algorithm.hidden_width:>6}{c.training.total_steps:>11,}  "
              f"{', '.join(tricks) or 'none (plain TD3)'}")
    print("* the default (`td3walker train` with no --preset); every value: td3walker/presets/NAME.toml")
    return 0


COMMANDS = {"train": cmd_train, "evaluate": cmd_evaluate, "compare": cmd_compare, "report": cmd_report,
            "demo": cmd_demo, "plot": cmd_plot, "average": cmd_average, "export": cmd_export, "sweep": cmd_sweep,
            "sweep-report": cmd_sweep_report, "tune": cmd_tune, "presets": cmd_presets}


def _format_warning(message, category, filename, lineno, line=None,
                    _python=warnings.formatwarning) -> str:  # Python's own, kept at import
    """td3walker's own warnings as one line, as its errors; another library's as Python prints them."""
    if Path(filename).resolve().is_relative_to(PACKAGE):
        return f"td3walker: warning: {message}\n"
    return _python(message, category, filename, lineno, line)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["sweep", "report"]:  # `td3walker sweep report DIR`, a command of its own
        argv = ["sweep-report"] + argv[2:]
    args = build_parser().parse_args(argv)
    python_format, warnings.formatwarning = warnings.formatwarning, _format_warning
    try:
        return COMMANDS[args.command](args)
    except TD3WalkerError as exc:
        print(f"td3walker: error: {exc.render(FLAGS)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("td3walker: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the output was piped into a reader that stopped (`| head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit flush does not fail too
        return 1
    finally:
        warnings.formatwarning = python_format


if __name__ == "__main__":
    sys.exit(main())
