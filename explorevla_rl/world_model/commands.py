"""CLI of the world model: ``train-tokenizer``, ``train-stage1``, ``train-perception``, ``analyze-bonus``,
``sample-futures``, ``eval-world-model``.

Example:
    >>> import argparse
    >>> from explorevla_rl.world_model.commands import register
    >>> parser = argparse.ArgumentParser()
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["train-stage1", "--scenes", "d", "--out", "c", "--resume"])
    >>> args.resume, args.preset, args.func.__name__
    (True, 'small', '_train_stage1')
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from explorevla_rl.choices import BONUS_SIGNALS, PERCEPTION_INPUTS

__all__ = ["register"]

#: `config.TOKENIZER_PRESETS`'s names (listed here so that building the parser imports no torch; a test
#: keeps both equal)
TOKENIZER_PRESET_NAMES = ("default", "fine")
TOKENIZER_PRESET_HELP = (
    "the small preset's tokenizer: default (16 x 16 patches, 4 x 7 tokens, K=256) or fine (8 x 8 patches, "
    "8 x 14 tokens, K=1024, residual blocks, squared error: keeps lane markings and most agents, several "
    "times slower to train; TokenizerConfig.fine) (default %(default)s)"
)


def _tokenizer_config(args: argparse.Namespace):
    """The `TokenizerConfig` of ``--preset`` and ``--tokenizer-preset``."""
    from explorevla_rl.world_model.config import TokenizerConfig

    if args.preset == "paper":
        if args.tokenizer_preset != "default":
            raise ValueError(
                f"--tokenizer-preset {args.tokenizer_preset} is a preset of the small 64 x 112 frames; "
                "with --preset paper leave it out"
            )
        return TokenizerConfig.paper()
    return TokenizerConfig.preset(args.tokenizer_preset)


def _stage1_config(args: argparse.Namespace):
    from explorevla_rl.world_model.config import ModelConfig, Stage1Config
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

    overrides = {
        k: v
        for k, v in {
            "pretrain_steps": args.pretrain_steps,
            "sft_steps": args.sft_steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "tokenizer_steps": args.tokenizer_steps,
            "seed": args.seed,
            "device": args.device,
            "tokenizer_checkpoint": args.tokenizer_checkpoint,
            "counterfactuals_per_scene": args.counterfactuals,
            "counterfactual_max_shift_m": args.counterfactual_shift_m,
            "counterfactual_change_weight": args.counterfactual_change_weight,
        }.items()
        if v is not None
    }
    common = dict(resume=args.resume, progress=not args.no_progress,
                  pretrained_tokenizer=not args.train_tokenizer)
    tokenizer = _tokenizer_config(args)
    warp_camera = SYNTHETIC_CAMERA if args.future_warp else None
    if args.preset == "paper":
        config = Stage1Config.paper(scenes=args.scenes, out=args.out, **common, **overrides)
        config.model = dataclasses.replace(config.model, privileged_agents=args.privileged_agents,
                                           future_warp_camera=warp_camera)
        return config
    model = ModelConfig(tokenizer=tokenizer, privileged_agents=args.privileged_agents,
                        future_warp_camera=warp_camera)
    return Stage1Config(scenes=args.scenes, out=args.out, model=model, **common, **overrides)


def _train_stage1(args: argparse.Namespace) -> int:
    from explorevla_rl.training.stage1 import train_stage1
    from explorevla_rl.world_model.checkpoint import read_extra

    out = train_stage1(_stage1_config(args))
    extra = read_extra(out)
    print(json.dumps({k: v for k, v in extra.items() if not isinstance(v, dict)}, indent=2))
    print(f"checkpoint: {out}")
    return 0


def _train_tokenizer(args: argparse.Namespace) -> int:
    import torch

    from explorevla_rl.scenes import SceneDataset
    from explorevla_rl.training.tokenizer_training import (
        counterfactual_frames,
        fit_tokenizer,
        reconstruction_metrics,
        training_frames,
    )
    from explorevla_rl.world_model.checkpoint import save_tokenizer
    from explorevla_rl.world_model.data import load_scene_arrays

    torch.set_num_threads(args.threads)
    config = _tokenizer_config(args)
    train = load_scene_arrays(args.scenes, split="train")
    test = load_scene_arrays(args.scenes, split="test")
    rgb, depth = training_frames(train)
    if args.counterfactuals > 0:  # rendered again: synthetic scenes only
        ds = SceneDataset(args.scenes, split="train")
        cf_rgb, cf_depth = counterfactual_frames(
            [ds[i] for i in range(len(ds))], per_scene=args.counterfactuals, seed=args.seed
        )
        rgb, depth = torch.cat([rgb, cf_rgb]), torch.cat([depth, cf_depth])
    command = " ".join(["explorevla-rl", *sys.argv[1:]])

    def save(step: int, tok) -> None:
        save_tokenizer(args.out, tok, extra={"steps": step, "complete": False, "command": command})

    tok, history = fit_tokenizer(
        rgb,
        depth,
        config,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        device=args.device,
        progress=not args.no_progress,
        checkpoint_every=args.checkpoint_every,
        on_checkpoint=save,
    )
    metrics = reconstruction_metrics(tok, *training_frames(test))
    if set(SceneDataset(args.scenes, split="test").sources) == {"synthetic"}:
        from explorevla_rl.world_model.evaluation import render_backgrounds, tokenizer_metrics

        ds_test = SceneDataset(args.scenes, split="test")
        bg_rgb, bg_depth = render_backgrounds([ds_test[i] for i in range(len(ds_test))])
        frames_rgb = torch.cat([test.image, test.future_image[:, None]], 1).flatten(0, 1)
        frames_depth = torch.cat([test.depth_m, test.future_depth_m[:, None]], 1).flatten(0, 1)
        metrics["agents"] = tokenizer_metrics(tok, frames_rgb, frames_depth, bg_rgb.flatten(0, 1),
                                              bg_depth.flatten(0, 1))
    last = {k: sum(h[k] for h in history[-50:]) / len(history[-50:]) for k in history[-1]}
    save_tokenizer(args.out, tok, extra={"steps": args.steps, "complete": True, "command": command,
                                         "num_train_frames": int(rgb.shape[0]), "train_loss_last50": last,
                                         "test": metrics})
    print(json.dumps(metrics, indent=2))
    return 0


def _train_perception(args: argparse.Namespace) -> int:
    import torch

    from explorevla_rl.training.perception import train_perception_checkpoint

    torch.set_num_threads(args.threads)
    given = (("epochs", args.epochs), ("learning_rate", args.lr), ("frames", args.frames),
             ("inputs", args.inputs))
    settings = {k: v for k, v in given if v is not None}
    eval_splits = () if args.eval_split is None else (args.eval_split,)
    _, quality = train_perception_checkpoint(
        args.scenes, args.out, split=args.split, extra_scenes=args.extra_scenes, eval_splits=eval_splits,
        seed=args.seed, device=args.device, extra={"command": " ".join(["explorevla-rl", *sys.argv[1:]])},
        **settings)
    print(json.dumps(quality, indent=2))
    return 0


def _analyze_bonus(args: argparse.Namespace) -> int:
    from explorevla_rl.world_model.analysis import analyze_bonus, format_table

    result = analyze_bonus(
        args.scenes,
        args.checkpoint,
        split=args.split,
        scene_type=args.scene_type,
        samples_per_scene=args.samples_per_scene,
        seed=args.seed,
        max_scenes=args.max_scenes,
        json_out=args.json,
        plot=args.plot,
        device=args.device,
        signal=args.signal,
    )
    print(format_table(result))
    return 0


def _sample_futures(args: argparse.Namespace) -> int:
    import torch

    from explorevla_rl.scenes import SceneDataset
    from explorevla_rl.world_model.analysis import plot_future_samples
    from explorevla_rl.world_model.checkpoint import load_checkpoint
    from explorevla_rl.world_model.data import load_scene_arrays

    model, _ = load_checkpoint(args.checkpoint, device=args.device)
    data = load_scene_arrays(args.scenes, split=args.split)
    gen = torch.Generator().manual_seed(args.seed)
    rows = torch.randperm(len(data), generator=gen)[: args.rows]
    part = data.select(rows)
    scenes = None
    if args.shifts:  # the counterfactual rows: rendered again, so synthetic scenes only
        ds = SceneDataset(args.scenes, split=args.split)
        if ds.sources[int(part.indices[0])] != "synthetic":
            raise ValueError("sample-futures --shifts needs synthetic scenes (pass --shifts with no value)")
        scenes = [ds[int(part.indices[0])]]
    png = plot_future_samples(model, part, args.out, num_rows=args.rows, scenes=scenes, shifts_m=args.shifts)
    print(png)
    return 0


def _eval_world_model(args: argparse.Namespace) -> int:
    from explorevla_rl.world_model.evaluation import run_eval_world_model

    result = run_eval_world_model(
        args.scenes,
        args.checkpoint,
        split=args.split,
        max_scenes=args.max_scenes,
        json_out=args.json,
        device=args.device,
        steps=args.steps,
    )
    print(json.dumps({k: result[k] for k in ("tokenizer", "future", "num_scenes")}, indent=2))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the world-model commands to the ``explorevla-rl`` parser."""
    preset_default = "default: the --preset's (Stage1Config, or Stage1Config.paper)"
    p = subparsers.add_parser("train-tokenizer", help="train the LFQ image tokenizer (RGB + depth)")
    p.add_argument("--scenes", type=Path, required=True, help="scene dataset directory (train/test splits)")
    p.add_argument("--out", type=Path, required=True, help="tokenizer checkpoint directory")
    p.add_argument("--preset", choices=("small", "paper"), default="small",
                   help="small: the CPU-scale tokenizer; paper: 256x448 images, K=8192 (default %(default)s)")
    p.add_argument("--tokenizer-preset", choices=sorted(TOKENIZER_PRESET_NAMES), default="default",
                   help=TOKENIZER_PRESET_HELP)
    p.add_argument("--steps", type=int, default=300, help="optimizer steps (default %(default)s)")
    p.add_argument("--batch-size", type=int, default=16, help="frames per step (default %(default)s)")
    p.add_argument("--lr", type=float, default=2e-3, help="AdamW learning rate (default %(default)s)")
    p.add_argument(
        "--counterfactuals",
        type=int,
        default=0,
        help="futures per train scene rendered along counterfactual trajectories, added to the training "
        "frames (synthetic scenes only; default %(default)s)",
    )
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="also save the tokenizer every N steps (default %(default)s: only at the end)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seeds initialisation and batches (default %(default)s)")
    p.add_argument("--device", default="cpu",
                   help="torch device: cpu, cuda, cuda:1, ... (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train_tokenizer)

    p = subparsers.add_parser(
        "train-perception",
        help="the agents ahead from the camera: a small network supervised by the logged agents "
             "(explorevla_rl.world_model.AgentPerception), read by the residual GRPO head "
             "(grpo --perception-checkpoint)")
    p.add_argument("--scenes", type=Path, required=True, help="scene dataset directory")
    p.add_argument("--out", type=Path, required=True, help="perception checkpoint directory")
    p.add_argument("--split", default="train", help="the split it learns from (default %(default)s)")
    p.add_argument("--extra-scenes", type=Path, nargs="+", default=[], metavar="DIR",
                   help="more labelled scenes to learn from, every split of each dataset (the same world "
                        "from other dataset seeds, `scenes generate --seed S`; never held-out or test ones)")
    p.add_argument("--frames", type=int, default=None,
                   help="the latest frames it reads (default: all the scenes hold)")
    p.add_argument("--inputs", choices=PERCEPTION_INPUTS, default=None,
                   help="the frames stacked, or the current frame and its differences to the earlier ones "
                        "(default: train_agent_perception's)")
    p.add_argument("--eval-split", default=None,
                   help="also report R^2 on this split (e.g. test; it is not trained on)")
    p.add_argument("--epochs", type=int, default=None,
                   help="passes over the scenes (default: train_agent_perception's)")
    p.add_argument("--lr", type=float, default=None,
                   help="AdamW learning rate (default: train_agent_perception's)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seeds weights and shuffles (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, ... (default %(default)s)")
    p.set_defaults(func=_train_perception)

    p = subparsers.add_parser("train-stage1", help="stage 1: tokenizer, world-model pre-training, SFT")
    p.add_argument("--scenes", type=Path, required=True, help="scene dataset directory (train/test splits)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint directory (created; resumable)")
    p.add_argument(
        "--preset",
        choices=("small", "paper"),
        default="small",
        help="small: CPU-scale defaults; paper: 256x448, K=8192, lr 3e-5 (default %(default)s)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT's last checkpoint")
    p.add_argument("--tokenizer-preset", choices=sorted(TOKENIZER_PRESET_NAMES), default="default",
                   help=TOKENIZER_PRESET_HELP)
    p.add_argument("--tokenizer-checkpoint", "--tokenizer", dest="tokenizer_checkpoint", type=Path,
                   default=None, metavar="DIR",
                   help="start from this tokenizer (a train-tokenizer output of the same preset) instead of "
                   "training one")
    p.add_argument("--train-tokenizer", action="store_true",
                   help="train a tokenizer even where the package ships weights for the preset (fine: "
                   "explorevla_rl.world_model.pretrained)")
    p.add_argument("--privileged-agents", action="store_true",
                   help="the model also reads the true agents ahead (explorevla_rl.scenes.privileged): a "
                   "diagnosis model that sees what the camera-only policy may miss, not a deployable policy")
    p.add_argument("--future-warp", action="store_true",
                   help="the future positions also read the current frame warped to each trajectory's "
                   "pose at the future frame's time (explorevla_rl.world_model.warp; the synthetic world's "
                   "camera)")
    p.add_argument("--pretrain-steps", type=int, default=None,
                   help=f"world-model pre-training steps (future-frame tokens; {preset_default})")
    p.add_argument("--sft-steps", type=int, default=None,
                   help=f"supervised fine-tuning steps of the trajectory head ({preset_default})")
    p.add_argument("--tokenizer-steps", type=int, default=None,
                   help=f"tokenizer steps when no --tokenizer-checkpoint is given ({preset_default})")
    p.add_argument("--batch-size", type=int, default=None, help=f"scenes per step ({preset_default})")
    p.add_argument("--lr", type=float, default=None, help=f"AdamW learning rate ({preset_default})")
    p.add_argument(
        "--counterfactuals",
        type=int,
        default=None,
        help="counterfactual futures rendered per train scene along speed-changed (and, with "
        f"--counterfactual-shift-m, shifted) trajectories (synthetic scenes only; {preset_default})",
    )
    p.add_argument("--counterfactual-shift-m", type=float, default=None, metavar="M",
                   help="counterfactual trajectories are also shifted sideways by up to M metres "
                   f"({preset_default})")
    p.add_argument("--counterfactual-change-weight", type=float, default=None, metavar="W",
                   help="the future tokens a counterfactual changes weigh 1 + W in the loss "
                   f"({preset_default})")
    p.add_argument("--seed", type=int, default=None,
                   help=f"seeds initialisation and batches ({preset_default})")
    p.add_argument("--device", default=None,
                   help=f"torch device: cpu, cuda, cuda:1, ... ({preset_default})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train_stage1)

    p = subparsers.add_parser(
        "analyze-bonus", help="the paper's Table 3: bonus of speed vs direction changes"
    )
    p.add_argument("--scenes", type=Path, required=True, help="scene dataset directory")
    p.add_argument("--checkpoint", type=Path, required=True, help="stage-1 checkpoint directory")
    p.add_argument("--json", type=Path, default=None, help="write the table as JSON here")
    p.add_argument("--plot", type=Path, default=None, help="write the bonus-vs-L2 scatter plot (png) here")
    p.add_argument("--split", default="test", help="which split of the dataset (default %(default)s)")
    p.add_argument("--scene-type", default="straight",
                   help="scenes of this type are perturbed (the synthetic world's road types: straight, "
                   "curve, intersection, merge; default %(default)s)")
    p.add_argument(
        "--signal",
        choices=BONUS_SIGNALS,
        default="entropy",
        help="bonus from the plain mean token entropy (default: the paper's eq. 5-6, what GRPO uses) or "
        "from the entropy gain over the model's own plan; the table shows both",
    )
    p.add_argument("--samples-per-scene", type=int, default=4,
                   help="perturbations of each kind per scene (default %(default)s)")
    p.add_argument("--max-scenes", type=int, default=None, metavar="N",
                   help="use only the first N scenes of that type (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seeds the perturbations (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, ... (default %(default)s)")
    p.set_defaults(func=_analyze_bonus)

    p = subparsers.add_parser("sample-futures", help="picture: current, true and predicted future frames")
    p.add_argument("--scenes", type=Path, required=True, help="scene dataset directory")
    p.add_argument("--checkpoint", type=Path, required=True, help="stage-1 checkpoint directory")
    p.add_argument("--out", type=Path, required=True, help="png path")
    p.add_argument("--split", default="test", help="which split of the dataset (default %(default)s)")
    p.add_argument("--rows", type=int, default=4, help="scenes shown, one per row (default %(default)s)")
    p.add_argument(
        "--shifts",
        type=float,
        nargs="*",
        default=[1.5, -1.5],
        help="counterfactual rows for the first scene: the expert trajectory shifted sideways by these "
        "metres (left > 0), true render beside prediction (synthetic scenes; no value: none)",
    )
    p.add_argument("--seed", type=int, default=0, help="seeds which scenes are picked (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, ... (default %(default)s)")
    p.set_defaults(func=_sample_futures)

    p = subparsers.add_parser(
        "eval-world-model",
        help="tokenizer and future-prediction quality on synthetic scenes (agents, copy-last baseline, "
        "action sensitivity)",
    )
    p.add_argument("--scenes", type=Path, required=True, help="synthetic scene dataset directory")
    p.add_argument("--checkpoint", type=Path, required=True, help="stage-1 checkpoint directory")
    p.add_argument("--json", type=Path, default=None, help="write the results (and the dataset used) here")
    p.add_argument("--split", default="test", help="which split of the dataset (default %(default)s)")
    p.add_argument(
        "--max-scenes",
        type=int,
        default=100,
        help="the first N scenes of the split (default %(default)s; the main job's dataset has 400 test "
        "scenes)",
    )
    p.add_argument("--steps", type=int, default=8,
                   help="MaskGIT decoding steps of the predicted futures (default %(default)s)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, ... (default %(default)s)")
    p.set_defaults(func=_eval_world_model)
