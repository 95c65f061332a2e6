"""The main job: post-train a stage-1 driving policy with GRPO and the safety-gated exploration reward.

On a fresh clone, with no arguments, this script

1. generates the synthetic scenes (train and test splits) if they are absent;
2. trains stage 1 (tokenizer, world-model pre-training, planning fine-tuning), or loads the cached
   checkpoint when a complete one is there;
3. loads the agent perception the residual head reads (a small network that reads the last four frames
   and predicts the agents ahead; the package ships its weights, ``--train-perception`` trains one on
   logged agents, ``--no-perception`` leaves it out);
4. runs GRPO (stage 2) with R = PDMS + lambda * bonus where PDMS > delta;
5. evaluates the stage-1 and stage-2 policies on the test split (PDMS and every sub-score, plus the
   best-of-N rows and a no-RL control: stage 1's plans replaced by their polynomial fit in time), prints
   the table and writes ``metrics.json``;
6. saves bird's-eye plots of stage-1 against stage-2 trajectories on the same test scenes.

Everything goes under ``--out`` (default ``runs/grpo_navsim/``). The defaults finish in about 10 to 15
minutes on a 2-core CPU; ``--num-scenes``, ``--steps``, ``--model-size`` and ``--device cuda`` scale it.

    python examples/grpo_navsim.py
    python examples/grpo_navsim.py --num-scenes 2000 --steps 300 --model-size base --device cuda
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from explorevla_rl import defaults
from explorevla_rl.choices import BONUS_SIGNALS, NOISE_MODELS, POLICIES
from explorevla_rl.eval.curves import plot_training_curves
from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.eval.gap_share import gap_share
from explorevla_rl.eval.plots import plot_comparison
from explorevla_rl.eval.tables import markdown_table, paired_difference, to_json
from explorevla_rl.policies import functional as PF
from explorevla_rl.policies.fitted import FittedPlanner
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.synthetic import generate_dataset
from explorevla_rl.scenes.synthetic.render import check_past_frames
from explorevla_rl.training.builders import build_actor, load_policy_model, resolve_device
from explorevla_rl.training.config import REWARDS, GRPOConfig, small_cpu
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.training.perception import split_quality, train_perception_checkpoint
from explorevla_rl.training.stage1 import train_stage1
from explorevla_rl.world_model.checkpoint import load_agent_perception, read_extra
from explorevla_rl.world_model.config import TOKENIZER_PRESETS, ModelConfig, Stage1Config, TokenizerConfig
from explorevla_rl.world_model.pretrained import pretrained_perception_dir
from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

#: step 3's extra labelled scenes for the agent perception: how many, and their dataset seed (--seed + this)
PERCEPTION_SCENES = 4000
PERCEPTION_SEED_OFFSET = 101
#: --past-frames with --perception (its closing speeds are read from 1.5 s of frames)
PERCEPTION_PAST_FRAMES = 3
#: whether the camera-only residual head reads the agent perception when --perception is not given
PERCEPTION_BY_DEFAULT = True

#: --model-size -> (transformer, image size); "paper" is the paper's image scale and codebook
MODEL_SIZES = {
    "tiny": (dict(dim=64, num_layers=2, num_heads=4), defaults.IMAGE_HW_SMALL),
    "small": (dict(dim=128, num_layers=4, num_heads=4), defaults.IMAGE_HW_SMALL),
    "base": (dict(dim=256, num_layers=6, num_heads=8), defaults.IMAGE_HW_SMALL),
    "paper": (None, defaults.IMAGE_HW_REAL),
}


def build_parser(*, add_help: bool = True) -> argparse.ArgumentParser:
    """The main job's flags (``add_help=False``: a parent parser for scripts that add their own)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], add_help=add_help,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/grpo_navsim"), help="everything is written here")
    p.add_argument("--num-scenes", type=int, default=200, help="synthetic scenes to generate (train + test)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of the scenes in the test split")
    p.add_argument("--extra-train-scenes", type=int, default=640,
                   help="more training scenes after the --num-scenes; the test split stays the same 40 "
                        "scenes. On 160 training scenes stage 1 memorises them and GRPO's gains there do not "
                        "reach the test split (benchmarks/results/training.md)")
    p.add_argument("--extra-test-scenes", type=int, default=360,
                   help="more test scenes after the 40 of --num-scenes: 40 scenes measure a PDMS mean to "
                        "about +-4 points, 400 to about +-1.3 (training does not read them)")
    p.add_argument("--model-size", choices=sorted(MODEL_SIZES), default="tiny",
                   help="stage-1 transformer and image size (paper: the paper's image scale and codebook)")
    p.add_argument("--tokenizer-preset", choices=sorted(TOKENIZER_PRESETS), default="default",
                   help="stage 1's image tokenizer for the 64 x 112 sizes (TokenizerConfig.preset): default "
                        "(16 x 16 patches, K=256) or fine (8 x 8 patches, K=1024; the package ships its "
                        "weights, and stage 1 and GRPO's bonus run about 4x slower)")
    p.add_argument("--tokenizer-checkpoint", type=Path, default=None, metavar="DIR",
                   help="stage 1 starts from this tokenizer (a train-tokenizer output of the same preset) "
                        "instead of training one")
    p.add_argument("--tokenizer-steps", type=int, default=150,
                   help="stage 1: image tokenizer steps (when one is trained)")
    p.add_argument("--train-tokenizer", action="store_true",
                   help="train the fine preset's tokenizer instead of starting from the shipped weights")
    p.add_argument("--counterfactuals", type=int, default=0, metavar="K",
                   help="stage 1 also learns K futures per training scene rendered along other trajectories "
                        "(speed factors 0.5 to 1.6, and --counterfactual-shift-m): the world model learns "
                        "what a trajectory changes (default %(default)s)")
    p.add_argument("--counterfactual-shift-m", type=float, default=0.0, metavar="M",
                   help="the counterfactual trajectories are also shifted sideways by up to M metres "
                        "(default %(default)s)")
    p.add_argument("--future-warp", action="store_true",
                   help="the world model also reads the current frame warped to each trajectory's pose at "
                        "the future frame's time (explorevla_rl.world_model.warp, the synthetic camera)")
    p.add_argument("--privileged-agents", action="store_true",
                   help="a diagnosis run: the policy also reads the true agents ahead (explorevla_rl.scenes."
                        "privileged), not only the camera; see benchmarks/results/training.md")
    p.add_argument("--perception", action=argparse.BooleanOptionalAction, default=None,
                   help="the residual GRPO head also reads the agents ahead as a small network sees them in "
                        "the frames (trained on logged agents; explorevla_rl.world_model.AgentPerception). "
                        f"Default: {'on' if PERCEPTION_BY_DEFAULT else 'off'} for the camera-only residual "
                        "head, off for --policy lora and --privileged-agents "
                        "(benchmarks/results/training.md, round 7)")
    p.add_argument("--past-frames", type=int, default=None,
                   help="camera frames before the current one in the generated scenes, 0.5 s apart (up "
                        f"to 3; default: {PERCEPTION_PAST_FRAMES} with --perception, which reads them all, "
                        f"else {defaults.NUM_PAST_FRAMES}). The stage-1 model reads the latest two anyway")
    p.add_argument("--train-perception", action="store_true",
                   help="train the agent perception instead of starting from the shipped weights (which "
                        "read four 64 x 112 frames; other sizes and histories always train one)")
    p.add_argument("--perception-scenes", type=int, default=PERCEPTION_SCENES, metavar="N",
                   help="when the perception is trained: N more labelled scenes of the same world (dataset "
                        f"seed --seed + {PERCEPTION_SEED_OFFSET}, none of them trained on by GRPO or tested) "
                        "that it also learns from; its closing speeds need thousands "
                        "(benchmarks/results/training.md, round 7)")
    p.add_argument("--pretrain-steps", type=int, default=300, help="stage 1: world-model pre-training steps")
    p.add_argument("--sft-steps", type=int, default=1200, help="stage 1: trajectory fine-tuning steps")
    p.add_argument("--steps", type=int, default=None,
                   help="GRPO steps (collections; default: the small_cpu preset's)")
    p.add_argument("--policy", choices=POLICIES, default="residual",
                   help="what GRPO trains: a small residual head over the frozen stage-1 planner (default), "
                        "or LoRA adapters and the head of the stage-1 model (the paper's; "
                        "see benchmarks/results/training.md)")
    p.add_argument("--scenes-per-step", type=int, default=None,
                   help="scenes per GRPO collection (default: the small_cpu preset's for --policy)")
    p.add_argument("--group-size", type=int, default=defaults.GROUP_SIZE, help="GRPO trajectories per scene")
    p.add_argument("--learning-rate", type=float, default=None,
                   help="GRPO learning rate (default: the small_cpu preset's)")
    p.add_argument("--noise", choices=NOISE_MODELS, default=None,
                   help="exploration noise (default: the small_cpu preset's, kinematic; per_pose is the "
                        "paper's)")
    p.add_argument("--min-log-std", type=float, default=None,
                   help="floor on the sampling log-std of --noise per_pose (default: the small_cpu preset's)")
    p.add_argument("--reward", choices=REWARDS, default="safety_gated",
                   help="GRPO reward: PDMS + gated bonus, PDMS alone, or the bonus alone")
    p.add_argument("--bonus-signal", choices=BONUS_SIGNALS, default="entropy",
                   help="the bonus's signal: the paper's plain mean token entropy, or its gain over the "
                        "entropy of the model's own plan")
    p.add_argument("--best-of-n", type=int, default=defaults.BEST_OF_N,
                   help="samples per scene of the evaluation's best-of-N (†) rows")
    p.add_argument("--num-plots", type=int, default=6, help="test scenes to plot")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--seed", type=int, default=0, help="seeds the scenes, both stages and the evaluation")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (1 is the fastest on a shared or 2-core machine: two threads that "
                        "compete with other jobs made the tokenizer steps 10x slower)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.perception = wants_perception(args)
    if args.perception and args.policy != "residual":
        parser.error(f"--perception is read by the residual head; --policy {args.policy} has none (drop "
                     "--perception or use --policy residual)")
    args.past_frames = wanted_past_frames(args)
    try:
        check_past_frames(args.past_frames)
    except ValueError as e:
        parser.error(f"--past-frames: {e}")
    if args.perception_scenes < 0:
        parser.error(f"--perception-scenes must be >= 0, got {args.perception_scenes}")
    if args.perception and args.privileged_agents:
        parser.error("--privileged-agents already gives the head the true agents; --perception is for a "
                     "camera-only model (drop one of them)")
    return args


def wants_perception(args: argparse.Namespace) -> bool:
    """``--perception``, or its default: on for the camera-only residual head (`PERCEPTION_BY_DEFAULT`)."""
    if getattr(args, "perception", None) is not None:
        return bool(args.perception)
    return PERCEPTION_BY_DEFAULT and args.policy == "residual" and not args.privileged_agents


def wanted_past_frames(args: argparse.Namespace) -> int:
    """``--past-frames``, or its default: the history the perception reads when it runs, else the paper's."""
    if getattr(args, "past_frames", None) is not None:
        return int(args.past_frames)
    return PERCEPTION_PAST_FRAMES if wants_perception(args) else defaults.NUM_PAST_FRAMES


def prepare_scenes(args: argparse.Namespace) -> Path:
    """Step 1: the synthetic dataset under ``args.out / "scenes"``, generated when absent (scenes already
    there are used whatever their history, unless the perception needs a longer one)."""
    scenes_dir = args.out / "scenes"
    past_frames = wanted_past_frames(args)
    if not (scenes_dir / "index.json").is_file():
        total = args.num_scenes + args.extra_train_scenes + args.extra_test_scenes
        print(f"[1/6] generating {total} synthetic scenes in {scenes_dir}")
        generate_dataset(scenes_dir, num_scenes=args.num_scenes, seed=args.seed,
                         test_fraction=args.test_fraction, extra_train_scenes=args.extra_train_scenes,
                         extra_test_scenes=args.extra_test_scenes,
                         image_hw=MODEL_SIZES[args.model_size][1], workers=2, progress=not args.no_progress,
                         past_frames=past_frames)
    else:
        print(f"[1/6] using the scenes in {scenes_dir}")
        frames = SceneDataset(scenes_dir)[0].camera_image.shape[0]
        if wants_perception(args) and frames < past_frames + 1:
            raise SystemExit(f"the scenes in {scenes_dir} hold {frames} camera frames each, the perception "
                             f"reads {past_frames + 1} (--past-frames {past_frames}): pass --past-frames "
                             f"{frames - 1} or --no-perception, or another --out to generate new scenes")
    return scenes_dir


def stage1_config(args: argparse.Namespace, scenes_dir: Path, stage1_dir: Path, *,
                  device: torch.device, **changes: object) -> Stage1Config:
    """Step 2's settings: the ``--model-size`` model, the command line's stage-1 steps, ``changes``."""
    model_kwargs, image_hw = MODEL_SIZES[args.model_size]
    warp_camera = SYNTHETIC_CAMERA if args.future_warp else None
    if model_kwargs is None:
        if args.tokenizer_preset != "default":
            raise ValueError(f"--tokenizer-preset {args.tokenizer_preset} is a preset of the 64 x 112 sizes; "
                             "--model-size paper uses the paper's tokenizer: leave it out")
        model_config = dataclasses.replace(ModelConfig.paper(), privileged_agents=args.privileged_agents,
                                           future_warp_camera=warp_camera)
    else:
        model_config = ModelConfig(tokenizer=TokenizerConfig.preset(args.tokenizer_preset, image_hw=image_hw),
                                   privileged_agents=args.privileged_agents, future_warp_camera=warp_camera,
                                   **model_kwargs)
    values: dict[str, object] = dict(
        scenes=scenes_dir, out=stage1_dir, model=model_config, tokenizer_steps=args.tokenizer_steps,
        tokenizer_checkpoint=args.tokenizer_checkpoint, pretrained_tokenizer=not args.train_tokenizer,
        counterfactuals_per_scene=args.counterfactuals,
        counterfactual_max_shift_m=args.counterfactual_shift_m, pretrain_steps=args.pretrain_steps,
        sft_steps=args.sft_steps, seed=args.seed, device=str(device), resume=True,
        progress=not args.no_progress)
    values.update(changes)
    return Stage1Config(**values)


def prepare_stage1(args: argparse.Namespace, scenes_dir: Path, device: torch.device) -> Path:
    """Step 2: the stage-1 checkpoint under ``args.out / "stage1"``, trained unless a complete one exists."""
    stage1_dir = args.out / "stage1"
    if (stage1_dir / "config.json").is_file() and read_extra(stage1_dir).get("complete", False):
        print(f"[2/6] using the stage-1 checkpoint in {stage1_dir}")
        return stage1_dir
    print(f"[2/6] stage 1 ({args.model_size} model) -> {stage1_dir}")
    train_stage1(stage1_config(args, scenes_dir, stage1_dir, device=device))
    return stage1_dir


def prepare_perception(args: argparse.Namespace, scenes_dir: Path,
                       device: torch.device) -> tuple[Path, dict[str, dict[str, float]]]:
    """Step 3: the agent perception. The shipped weights when they read these scenes' frames
    (`explorevla_rl.world_model.pretrained`), unless ``--train-perception``; otherwise one under
    ``args.out / "perception"``, trained on the training split's logged agents and on ``--perception-scenes``
    more labelled scenes unless it exists. Returns it and its R^2 on the train and test splits (test: a
    record)."""
    image_hw = MODEL_SIZES[args.model_size][1]
    shipped = None if args.train_perception else pretrained_perception_dir(image_hw,
                                                                            frames=args.past_frames + 1)
    perception_dir = shipped if shipped is not None else args.out / "perception"
    if (perception_dir / "config.json").is_file():
        where = (f"the shipped agent perception (explorevla_rl/world_model/weights/{perception_dir.name}; "
                 "--train-perception trains one)" if shipped is not None
                 else f"the agent perception in {perception_dir}")
        print(f"[3/6] using {where}")
        net = load_agent_perception(perception_dir, device=device)
        quality = {split: split_quality(net, scenes_dir, split) for split in ("train", "test")}
    else:
        extra_dirs = [perception_scenes(args, image_hw)] if args.perception_scenes > 0 else []
        print(f"[3/6] agent perception -> {perception_dir}")
        _, quality = train_perception_checkpoint(scenes_dir, perception_dir, extra_scenes=extra_dirs,
                                                 eval_splits=("test",), seed=args.seed, device=device)
    _print_quality(quality)
    return perception_dir, quality


def perception_scenes(args: argparse.Namespace, image_hw: tuple[int, int]) -> Path:
    """The ``--perception-scenes`` more labelled scenes under ``args.out / "perception_scenes"``, generated
    when absent (dataset seed ``--seed`` + `PERCEPTION_SEED_OFFSET`, the run's history)."""
    extra_dir = args.out / "perception_scenes"
    if not (extra_dir / "index.json").is_file():
        print(f"[3/6] generating {args.perception_scenes} labelled scenes for the perception in {extra_dir}")
        generate_dataset(extra_dir, num_scenes=args.perception_scenes,
                         seed=args.seed + PERCEPTION_SEED_OFFSET, test_fraction=0.0, image_hw=image_hw,
                         workers=2, progress=not args.no_progress, past_frames=args.past_frames)
    return extra_dir


def _print_quality(quality: dict[str, dict[str, float]]) -> None:
    shown = [f"{name[3:]} {quality['train'][name]:.2f} / {quality['test'][name]:.2f}"
             for name in quality["train"]]
    print("      R^2 of the perceived agent features (train / test): " + ", ".join(shown))


def grpo_config(args: argparse.Namespace, scenes_dir: Path, stage1_dir: Path, out_dir: Path, *,
                device: torch.device, **changes: object) -> GRPOConfig:
    """Step 3's settings: the ``small_cpu`` preset with the command line's sizes (and ``changes``)."""
    values: dict[str, object] = dict(
        scenes=str(scenes_dir), stage1_checkpoint=str(stage1_dir), out_dir=str(out_dir), policy=args.policy,
        group_size=args.group_size, reward=args.reward, bonus_signal=args.bonus_signal, seed=args.seed,
        device=str(device), resume=True, progress=not args.no_progress)
    scenes = args.scenes_per_step or small_cpu(policy=args.policy).scenes_per_batch
    minibatch_scenes = scenes // 2 if scenes % 2 == 0 else scenes  # whole groups, a divisor of the batch
    values.update(batch_size=scenes * args.group_size, minibatch_size=minibatch_scenes * args.group_size)
    for name in ("steps", "learning_rate", "noise"):  # given on the command line, else the preset's
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    if args.min_log_std is not None:
        values["min_log_std"] = args.min_log_std
    values.update(changes)
    return small_cpu(**values)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}

    # ---- 1. scenes (generated once)
    t = time.perf_counter()
    scenes_dir = prepare_scenes(args)
    test_scenes = SceneDataset(scenes_dir, split="test")
    print(f"      {len(SceneDataset(scenes_dir, split='train'))} train / {len(test_scenes)} test scenes")
    timing["scenes_s"] = time.perf_counter() - t

    # ---- 2. stage 1 (cached when complete)
    t = time.perf_counter()
    stage1_dir = prepare_stage1(args, scenes_dir, device)
    timing["stage1_s"] = time.perf_counter() - t

    # ---- 3. the agent perception the residual head reads (cached when present)
    t = time.perf_counter()
    perception: dict[str, object] = {}
    if args.perception:  # the residual head of a camera-only model (parse_args checks)
        perception_dir, perception["r2"] = prepare_perception(args, scenes_dir, device)
        perception["checkpoint"] = str(perception_dir)
    else:
        print("[3/6] no agent perception (the head reads the ego status)")
    timing["perception_s"] = time.perf_counter() - t

    # ---- 4. stage 2: GRPO with the safety-gated exploration reward
    t = time.perf_counter()
    config = grpo_config(args, scenes_dir, stage1_dir, out / "grpo", device=device,
                         perception_checkpoint=perception.get("checkpoint"))
    print(f"[4/6] GRPO: {config.steps} steps x {config.scenes_per_batch} scenes x G={config.group_size}, "
          f"reward={config.reward} (delta={config.safety_delta}, lambda={config.bonus_weight}, bonus signal "
          f"{config.bonus_signal})")
    summary = train_grpo(config)
    timing["grpo_s"] = time.perf_counter() - t

    # ---- 5. evaluation of both stages on the test split
    t = time.perf_counter()
    print(f"[5/6] evaluating on the test split ({len(test_scenes)} scenes, best of {args.best_of_n})")
    results = {}
    for name, checkpoint in (("stage1", stage1_dir), ("stage2", Path(summary["checkpoint"]))):
        # the mean plan is the model's; the best-of-N samples are drawn with GRPO's exploration noise
        actor = build_actor(load_policy_model(checkpoint, device=device), config)
        results[name] = evaluate(actor, test_scenes, version=config.pdm_version, best_of_n=args.best_of_n,
                                 seed=args.seed, return_trajectories=True)  # the same draws for both stages
    # the no-RL control: stage 1's plans replaced by their polynomial fit in time (what GRPO's smoothing
    # coefficient, when the noise has one, can learn at most for every scene)
    degree = getattr(config.noise_model(), "smoothing_degree", PF.SMOOTHING_DEGREE)
    fitted = build_actor(FittedPlanner(load_policy_model(stage1_dir, device=device), degree=degree), config)
    results["stage1_fitted"] = evaluate(fitted, test_scenes, version=config.pdm_version, seed=args.seed,
                                        return_trajectories=True)
    best = f"best_of_{args.best_of_n}"
    table = markdown_table({"stage 1 (imitation)": results["stage1"],
                            f"stage 1, plans fitted (degree {degree}, no RL)‡": results["stage1_fitted"],
                            "stage 2 (GRPO)": results["stage2"],
                            f"stage 1, best of {args.best_of_n}†": results["stage1"][best],
                            f"stage 2, best of {args.best_of_n}†": results["stage2"][best]},
                           version=config.pdm_version)
    print(table)
    print(f"† best of {args.best_of_n} samples per scene (GRPO's exploration noise, {config.noise}), "
          "chosen by the PDM scorer (an oracle upper bound)")
    print(f"‡ every stage-1 plan replaced by its degree-{degree} polynomial fit in time: the part of a gain "
          "that a deterministic smoother gives without RL")
    change = paired_difference(results["stage2"]["scene_scores"], results["stage1"]["scene_scores"])
    print(f"stage 2 - stage 1: {100 * change['delta']:+.2f} +- {100 * change['se']:.2f} points (paired "
          f"standard error over {change['num_scenes']} scenes; better in {change['better']}, worse in "
          f"{change['worse']})")
    control = paired_difference(results["stage2"]["scene_scores"], results["stage1_fitted"]["scene_scores"])
    print(f"stage 2 - stage 1 fitted: {100 * control['delta']:+.2f} +- {100 * control['se']:.2f} points "
          f"(what RL adds beyond the smoother)")
    closed = gap_share(results["stage2"]["scene_scores"], results["stage1"]["scene_scores"],
                       results["stage1"]["best_scene_scores"], seed=args.seed)
    print(f"stage 2 closes {100 * closed['share']:.0f} % of the gap to stage 1's best of {args.best_of_n} "
          f"(95 % interval over scenes: {100 * closed['low']:.0f} % to {100 * closed['high']:.0f} %)")
    timing["eval_s"] = time.perf_counter() - t

    # ---- 6. bird's-eye plots: stage 1 against stage 2 on the same test scenes
    t = time.perf_counter()
    k = min(args.num_plots, len(test_scenes))
    plots = plot_comparison(test_scenes.batch(list(range(k))),
                            {"stage 1": results["stage1"]["trajectories"][:k],
                             "stage 2": results["stage2"]["trajectories"][:k]}, out / "plots",
                            version=config.pdm_version)
    scalars = Path(config.out_dir) / "logs" / config.exp_name / "scalars"
    if scalars.is_dir():  # the run's CSV logs (logger="csv")
        plots.append(plot_training_curves(scalars, out / "plots" / "curves.png", evals=summary["evals"],
                                          score="pdms" if config.pdm_version == "v1" else "epdms",
                                          title=f"GRPO learning curves ({config.steps} steps, seed "
                                                f"{config.seed}; the probe: fixed train scenes and noise)"))
    print(f"[6/6] {len(plots)} plots in {out / 'plots'}")
    timing["plots_s"] = time.perf_counter() - t

    metrics = {name: {k: v for k, v in r.items() if k not in ("trajectories", "tokens", "scene_scores",
                                                                     "best_scene_scores")}
               for name, r in results.items()}
    metrics["stage2_minus_stage1"] = change
    metrics["stage2_minus_stage1_fitted"] = control
    metrics["stage2_share_of_best_of_n_gap"] = closed
    metrics["grpo"] = {"steps": summary["steps"], "reward": config.reward,
                       "config": dataclasses.asdict(config),
                       "last_step": summary["history"][-1] if summary["history"] else None}
    metrics["perception"] = perception
    metrics["timing_s"] = timing
    metrics["command"] = " ".join(["python", *sys.argv])
    (out / "metrics.json").write_text(to_json(metrics))
    (out / "table.md").write_text(table + "\n")
    delta = metrics["stage2"]["pdms"] - metrics["stage1"]["pdms"] if config.pdm_version == "v1" else None
    print(json.dumps({"stage1_pdms": metrics["stage1"].get("pdms"),
                      "stage2_pdms": metrics["stage2"].get("pdms"), "delta": delta, "delta_se": change["se"],
                      "metrics": str(out / "metrics.json"), "timing_s": timing}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
