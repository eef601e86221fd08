"""`hiervla-study`: on the same data and compute, does HierVLA reach high LIBERO success, and beat LeRobot's
own policies (SmolVLA, ACT, Diffusion Policy)?

    hiervla-study [--suite libero_object] [--task-ids 0 1 2 3 4] [--policies hiervla smolvla act diffusion]
                  [--train-minutes 40] [--eval-episodes 10] [--image-size 128] [--demos-per-task 40]
                  [--workdir DIR] [--steps demos train eval report] [--quick]
    hiervla-study --steps probe --policies act [--probe-lrs 1e-4 1e-3] [--probe-steps 400] --workdir DIR

Steps (default all, in order): `demos` (scripted-expert demonstrations from init states >= 10), `train`
(each policy from random initialisation for the same wall-clock budget), `eval` (`lerobot-eval` on init
states 0..E-1, task by task), `report` (results.json, tables, plots). Every step skips what is done: rerun
the same command after an interruption and the study continues where it stopped. `probe` runs only when
asked: a short run per learning rate on the training data, scored by its late training loss (`<workdir>/probe.json`),
to choose the `--policy-flag` learning rates before training.

Python API: `run_study(settings: Settings, workdir, steps=DEFAULT_STEPS, results_dir=None) -> dict`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from lerobot_hiervla.atomic_io import atomic_write_text
from lerobot_hiervla.study.protocol import (
    DEFAULT_STEPS, FROZEN_FOR_DATA, FROZEN_FOR_EVAL, FROZEN_FOR_MODELS, KNOWN_POLICIES, STEPS, Layout, Settings,
    parse_policy_flags, quick_settings, user_policy_flags,
)


class SettingsConflict(ValueError):
    pass


def check_and_store_settings(s: Settings, layout: Layout) -> None:
    """Refuse settings that contradict data, models or evaluations already in the workdir; then store them.
    A policy's flags may change only while none of its runs exist, or when one diverged (it is trained again)."""
    from lerobot_hiervla.study.divergence import divergence
    from lerobot_hiervla.study.train import run_names

    if layout.settings.exists():
        old = json.loads(layout.settings.read_text())
        made = [(FROZEN_FOR_DATA, (layout.data / "meta").exists(), "recorded demonstrations"),
                (FROZEN_FOR_MODELS, layout.runs.exists(), "trained models"),
                (FROZEN_FOR_EVAL, layout.evals.exists(), "evaluations")]
        for keys, exists, what in made:
            for k in keys:
                if exists and k in old and old[k] != getattr(s, k):
                    raise SettingsConflict(
                        f"--{k.replace('_', '-')}={getattr(s, k)} conflicts with {old[k]} used for the {what} in "
                        f"{layout.root}; use another --workdir or the same setting")
        for q in (q for q in KNOWN_POLICIES if layout.run(q).exists()):  # a trained policy's flags are frozen
            before, now = user_policy_flags(q, old.get("policy_flags", {})), user_policy_flags(q, s.policy_flags)
            if before != now and not any(divergence(layout, run) for run in run_names(q)):  # diverged: retrained
                raise SettingsConflict(
                    f"--policy-flag for {q}: {now or 'none'} conflicts with {before or 'none'} used to train it in "
                    f"{layout.root}; give the same --policy-flag options on every rerun (or use another --workdir)")
    layout.root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(layout.settings, json.dumps(s.to_json(), indent=1))


def run_study(settings: Settings, workdir, steps=DEFAULT_STEPS, results_dir=None, say=print) -> dict:
    from lerobot_hiervla.libero.offline import ensure_libero_config
    from lerobot_hiervla.study.data import make_demos, make_vlm
    from lerobot_hiervla.study.evaluate import Evaluator
    from lerobot_hiervla.study.ledger import Ledger
    from lerobot_hiervla.study.probe import Prober
    from lerobot_hiervla.study.report import write_report
    from lerobot_hiervla.study.train import Trainer, training_order

    unknown = [p for p in settings.policies if p not in KNOWN_POLICIES]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; known: {', '.join(KNOWN_POLICIES)}")
    for flag, n in (("--eval-workers", settings.eval_workers), ("--demo-workers", settings.demo_workers)):
        if n < 1:
            raise ValueError(f"{flag}={n} must be >= 1")
    if len(set(settings.sweep_seeds)) != len(settings.sweep_seeds) or settings.seed in settings.sweep_seeds:
        raise ValueError(f"--sweep-seeds={settings.sweep_seeds}: give distinct seeds other than the study's own "
                         f"evaluation seed {settings.seed}, which the sweep always uses")
    if settings.sweep_seeds and not settings.nas_sweep:
        raise ValueError("--sweep-seeds repeats the n_action_steps sweep, which --no-nas-sweep (or --quick) turns "
                         "off; add --nas-sweep or drop --sweep-seeds")
    if settings.eval_episodes > settings.init_state_offset:
        raise ValueError(f"--eval-episodes={settings.eval_episodes} would evaluate on init states the demos use "
                         f"(recording starts at init state {settings.init_state_offset})")
    layout = Layout(workdir)
    check_and_store_settings(settings, layout)
    layout.logs.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(layout.ledger)
    ensure_libero_config()
    out: dict = {"workdir": str(layout.root)}
    t0 = time.time()
    for step in STEPS:
        if step not in steps:
            continue
        say(f"== {step}")
        if step == "demos":
            out["demos"] = make_demos(settings, layout, ledger, say)
        elif step == "probe":
            make_vlm(settings, layout, say)
            out["probe"] = Prober(settings, layout, ledger, say).run_all()
        elif step == "train":
            make_vlm(settings, layout, say)
            trainer = Trainer(settings, layout, ledger, say)
            out["train"] = {p: trainer.train_policy(p) for p in training_order(settings.policies)}
        elif step == "eval":
            out["eval_skipped"] = Evaluator(settings, layout, ledger, say).run_all()
        elif step == "report":
            out["report"] = write_report(settings, layout, ledger, Path(results_dir or "docs/study"))
    say(f"study steps {', '.join(s for s in STEPS if s in steps)} finished in {time.time() - t0:.0f}s")
    return out


def parser() -> argparse.ArgumentParser:
    d = Settings()
    p = argparse.ArgumentParser(prog="hiervla-study", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default=d.suite)
    p.add_argument("--task-ids", type=int, nargs="+", default=d.task_ids)
    p.add_argument("--policies", nargs="+", default=d.policies, help=f"any of {', '.join(KNOWN_POLICIES)}")
    p.add_argument("--train-minutes", type=float, default=d.train_minutes,
                   help="wall-clock training budget per policy (HierVLA: both stages, 1/3 + 2/3)")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="init states 0..E-1 per task")
    p.add_argument("--image-size", type=int, default=d.image_size, help="recording and evaluation image size")
    p.add_argument("--demos-per-task", type=int, default=d.demos_per_task)
    p.add_argument("--val-episodes", type=int, default=d.val_episodes,
                   help="recorded episodes per task held out of training (a validation split; default 0)")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--workdir", default="outputs/hiervla_study")
    p.add_argument("--results-dir", default="docs/study", help="where results.json, README.md and plots go")
    p.add_argument("--steps", nargs="+", default=list(DEFAULT_STEPS), choices=STEPS,
                   help=f"default: {' '.join(DEFAULT_STEPS)}; they run in the order {' '.join(STEPS)}")
    p.add_argument("--probe-lrs", type=float, nargs="+", default=d.probe_lrs, metavar="LR",
                   help="--steps probe: learning rates to try per policy; its LeRobot default is always added")
    p.add_argument("--probe-steps", type=int, default=d.probe_steps,
                   help="--steps probe: training steps per learning rate (40 with --quick); recorded per policy, so "
                        "a slow policy can be probed in its own invocation with fewer")
    p.add_argument("--no-nas-sweep", dest="nas_sweep", action="store_false",
                   help="skip the n_action_steps sweep (1, 2, 3, 5, 10) of the final HierVLA")
    p.add_argument("--nas-sweep", dest="nas_sweep", action="store_true", help="run it with --quick too")
    p.add_argument("--sweep-seeds", type=int, nargs="+", default=d.sweep_seeds, metavar="SEED",
                   help="evaluate the n_action_steps sweep again at these lerobot-eval seeds (the same init "
                        "states, other sampling noise); the report pools them with the main seed")
    p.add_argument("--no-curve", dest="curve", action="store_false",
                   help="skip evaluating intermediate checkpoints (learning curve)")
    p.add_argument("--no-ema-eval", dest="ema_eval", action="store_false",
                   help="skip evaluating HierVLA's checkpoints with the weight average its stage 2 keeps "
                        "(--policy.act_with_ema=true; the final one, and the intermediate ones with the curve)")
    p.add_argument("--ema-eval", dest="ema_eval", action="store_true", help="run it with --quick too")
    p.add_argument("--prefetch-eval", type=int, default=d.prefetch_eval, metavar="K",
                   help="also evaluate the final HierVLA with its next skill computed K steps early "
                        "(--policy.skill_prefetch_steps=K; default 0: off)")
    p.add_argument("--eval-workers", type=int, default=d.eval_workers, metavar="N",
                   help="lerobot-eval processes at once, each on its own (policy, task) with cores/N torch threads "
                        "(default 1)")
    p.add_argument("--demo-workers", type=int, default=d.demo_workers, metavar="N",
                   help="simulator processes recording demonstrations at once (default 1; the episodes do not "
                        "depend on it)")
    p.add_argument("--policy-flag", dest="policy_flag", action="append", default=[], metavar="POLICY=FLAG",
                   help="an extra lerobot-train flag for one policy, e.g. smolvla=--policy.optimizer_lr=1e-3 "
                        "(repeatable; HierVLA's apply to its ablations; use --policy.skill_stage_lr / "
                        "--policy.control_stage_lr for one HierVLA stage). Give the same ones on every rerun.")
    p.add_argument("--quick", action="store_true",
                   help="1 task, 3 demos, 3 min training per policy, 2 eval episodes of <= 100 steps, no sweep or curve")
    # Advanced (tests, smoke runs).
    p.add_argument("--episode-length", type=int, default=None,
                   help="cut evaluation episodes at N steps (default and 0: LeRobot's per-suite limit; 100 with --quick)")
    p.add_argument("--fixed-steps", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--vlm-size", choices=("small", "tiny"), default=d.vlm_size, help=argparse.SUPPRESS)
    p.add_argument("--n-checkpoints", type=int, default=d.n_checkpoints, help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=d.seed, help=argparse.SUPPRESS)
    p.add_argument("--init-state-offset", type=int, default=d.init_state_offset, help=argparse.SUPPRESS)
    return p


def settings_from_args(argv: list[str] | None = None) -> tuple[Settings, argparse.Namespace]:
    p = parser()
    args = p.parse_args(argv)
    fields = set(Settings.__dataclass_fields__) - {"quick", "policy_flags"}
    try:
        flags = parse_policy_flags(args.policy_flag)
    except ValueError as e:
        p.error(str(e))
    s = Settings(**{k: getattr(args, k) for k in fields}, policy_flags=flags)
    tokens = argv if argv is not None else sys.argv[1:]
    given = {a.dest for a in p._actions
             if any(t == o or t.startswith(o + "=") for o in a.option_strings for t in tokens)}
    if args.quick:
        s = quick_settings(s, given)
    if s.episode_length == 0:  # 0 = LeRobot's per-suite limit
        s.episode_length = None
    return s, args


def main(argv: list[str] | None = None) -> int:
    s, args = settings_from_args(argv)
    try:
        run_study(s, args.workdir, args.steps, args.results_dir)
    except (ValueError, RuntimeError) as e:
        print(f"hiervla-study: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: rerun the same command to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
