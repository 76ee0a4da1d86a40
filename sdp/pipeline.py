"""One call that runs a whole stage: demos in, a registry-ready StageOutputs out.

Workers call this between loading from and registering into the registry; notebooks call it too.

    outputs = run_stage(policy, "continual", {"can": demos}, train_cfg, new_expert_ids=[8, 9, 10, 11])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from sdp.artifacts import StageOutputs, export_stage
from sdp.config import RANDOM_CROP, VISION_TEMPERATURE, ModelConfig, TaskSpec, TrainConfig
from sdp.data.dataset import WindowDataset, split_episodes
from sdp.data.types import DEFAULT_OBS_KEYS, DatasetError, DemoSet, canonical_obs_key, is_image_key
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import Checkpoint, Progress, TrainResult, train
from sdp.transfer import pick_source, warm_start_from
from sdp.usage import compute_usage

# Transfer's observation encoder gets a residual MLP this wide. docs/transfer_study.md: on stack at
# 1000 steps it took success from 0.08 to 0.28 (n=50) for 10,432 more parameters, which puts
# transfer at 0.62% of the default model, above the 0.5% aim and inside the 2% ceiling.
TRANSFER_ENCODER_HIDDEN = 64

# Transfer gives the new task an FFN adapter this wide beside each layer's MoE (sdp/denoiser.py,
# FFNAdapter). docs/transfer_study.md, session 6, same lift -> can library, 1000 steps, n=50: stack
# went from 0.10 [0.04, 0.21] to 0.48 [0.35, 0.61] with them (BC loss 0.093 -> 0.066; from scratch
# 0.061 and 0.68), for 33,408 more parameters: 57,536 of 3.90M (1.47%), inside the 2% ceiling.
# The width is d / TRANSFER_FFN_ADAPTER_DIVISOR: 32 on the default model (d = 128).
TRANSFER_FFN_ADAPTER_DIVISOR = 4


# Transfer's default rank of the task's own low-rank trunk update (sdp/denoiser.py, TaskTrunk with
# rank > 0; 0: none, the shared trunk as it is). docs/transfer_study.md, session 15, from the default
# lift -> can chain at 1000 steps, n=50 a seed: stack went from 0.84 and 0.86 (seeds 0, 1) without it
# to 0.98 and 0.90 with it (from scratch: 0.90, 0.86; pooled 0.94 against 0.88), for 18,823 more
# trainable numbers: 76,359 of 3.92M (1.95%), inside the 2% ceiling.
TRANSFER_TRUNK_RANK = 2


def transfer_ffn_adapter(cfg: ModelConfig) -> int:
    """The FFN adapters' width r that a transfer stage gives its task by default."""
    return max(1, cfg.n_emb // TRANSFER_FFN_ADAPTER_DIVISOR)


# A continual stage asked for adapters (`adapter_options(stage, True)`, the learn body's `adapters`)
# gives its task norm adapters and a residual MLP this wide in its obs encoder, ahead of the frozen
# cond_encoder. docs/transfer_study.md, session 13: with 8 new experts per layer, square's 12,000-step
# stage after lift and can.
CONTINUAL_ADAPTER_HIDDEN = 256


def adapter_options(stage: Stage | str, adapters: bool | None) -> dict[str, Any]:
    """run_stage keywords for a stage's own adapters: None keeps the stage's defaults (transfer:
    norm adapters, obs MLP and FFN adapters; continual: none). True gives a continual stage norm
    adapters and an obs MLP of CONTINUAL_ADAPTER_HIDDEN (transfer has them already). False gives a
    transfer stage none (and no trunk update): routers and a linear obs encoder only, the paper's
    router-only transfer. Base and fft stages train everything and take no adapters."""
    if adapters is None:
        return {}
    stage = Stage(stage)
    if stage in (Stage.BASE, Stage.FFT):
        raise ValueError(f"adapters: a {stage.value} stage trains every parameter; it takes no adapters")
    if stage is Stage.CONTINUAL:
        return {"norm_adapters": True, "encoder_hidden": CONTINUAL_ADAPTER_HIDDEN} if adapters else {}
    return (
        {} if adapters else {"norm_adapters": False, "encoder_hidden": 0, "ffn_adapter": 0, "trunk_rank": 0}
    )


# A continual stage for a task of another embodiment (its action dim is not the trunk's: it has its
# own action projections) gets the same residual MLP in its obs encoder: its observations share
# nothing with what the frozen trunk was trained on. On the 6-joint test task after a lift base
# (tests/sdp/test_cross_embodiment_loss.py: 600 steps, tiny model, 2 new experts per layer), it took
# the training loss from 17%, 47% and 8% above a from-scratch model's (seeds 0-2; mean 24%) to 2%,
# 21% and 21% (mean 15%); an MLP of 128 gave 10%, 29% and -11% (mean 9%, more parameters).
OWN_ACTION_ENCODER_HIDDEN = 64


@dataclass(frozen=True)
class StageResult:
    outputs: StageOutputs
    train: TrainResult
    plan_expert_ids: list[int]


# robosuite's Panda with the OSC_POSE arm controller (sdp/sim/envs.py): a position delta, an
# axis-angle rotation delta (both in the base frame) and the gripper command.
PANDA_OSC_ACTION_NAMES = (
    "delta_x",
    "delta_y",
    "delta_z",
    "delta_rot_x",
    "delta_rot_y",
    "delta_rot_z",
    "gripper",
)


def action_names_for(demos: DemoSet, env: str | None) -> list[str] | None:
    """The dataset's own action names (a LeRobot import records them), else the Panda OSC names for
    a 7-dim dataset of a robosuite env, else None."""
    names = getattr(demos, "action_names", None)
    if names and len(names) == demos.action_dim:
        return [str(n) for n in names]
    if env and demos.action_dim == len(PANDA_OSC_ACTION_NAMES):
        return list(PANDA_OSC_ACTION_NAMES)
    return None


def task_spec_for(
    name: str, demos: DemoSet, obs_keys: list[str] | None = None, env: str | None = None
) -> TaskSpec:
    """A TaskSpec from a dataset: the named keys (default robomimic's low-dim set) with their dims.

    Camera keys (`<camera>_image`) among them become the task's cameras, at the frame size the
    dataset has (every camera the same size); read the demos with those keys for their frames.
    `env` None and no `env_name` in the file: a task with no simulator (it learns and serves, and
    cannot be evaluated)."""
    dims = demos.obs_dims
    keys = [canonical_obs_key(k) for k in (obs_keys or DEFAULT_OBS_KEYS)]
    cameras = [k for k in keys if is_image_key(k)]
    keys = [k for k in keys if not is_image_key(k)]
    missing = [k for k in keys if k not in dims] + [k for k in cameras if k not in demos.image_shapes]
    if missing:
        have = sorted(dims) + sorted(demos.image_shapes)
        raise DatasetError(f"the dataset has no observation {missing[0]!r}; it has {have}", field=missing[0])
    sizes = {demos.image_shapes[k][:2] for k in cameras}
    if len(sizes) > 1:
        raise DatasetError(
            f"the cameras {cameras} have different frame sizes {sorted(sizes)}", field=cameras[0]
        )
    env = env or demos.env_args.get("env_name") or None
    extra = (
        {
            "cameras": cameras,
            "image_size": sizes.pop(),
            "vision_temperature": VISION_TEMPERATURE,
            "random_crop": RANDOM_CROP,
        }
        if cameras
        else {}
    )
    return TaskSpec(
        name=name,
        obs_dims={k: dims[k] for k in keys},
        action_dim=demos.action_dim,
        env=env,
        action_names=action_names_for(demos, env),
        **extra,
    )


def prepare(spec: TaskSpec, demos: DemoSet, cfg: ModelConfig, val_fraction: float, seed: int):
    """(train windows, validation windows or None, normalizer fitted on the training demos)."""
    tr, va = split_episodes(len(demos.episodes), val_fraction, seed)
    train_ds = WindowDataset([demos.episodes[i] for i in tr], spec, cfg)
    val_ds = WindowDataset([demos.episodes[i] for i in va], spec, cfg) if va else None
    obs, act = train_ds.frames()
    return train_ds, val_ds, Normalizer.fit(obs, act)


def run_stage(
    policy: SparseDiffusionPolicy,
    stage: Stage | str,
    demos: dict[str, DemoSet],
    train_cfg: TrainConfig,
    *,
    obs_keys: dict[str, list[str] | None] | None = None,
    envs: dict[str, str | None] | None = None,
    new_expert_ids: list[int] | None = None,
    progress: Callable[[Progress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_checkpoint: Checkpoint | None = None,
    checkpoint_every: int = 0,
    with_mi: bool | None = None,
    warm_start: bool = True,
    encoder_hidden: int | None = None,
    norm_adapters: bool | None = None,
    ffn_adapter: int | None = None,
    vision_temperature: float | None = None,
    random_crop: bool | None = None,
    n_new_experts: int | None = None,
    own_trunk: bool = False,
    trunk_rank: int | None = None,
) -> StageResult:
    """Add the task(s) in `demos` to `policy` for `stage`, train, compute usage, and package it all.

    Transfer stages train at `train_cfg.transfer_lr` (unless None), without the MI term unless
    `with_mi=True` (it pushes a new router away from the experts older tasks use, the opposite of
    reuse), with `warm_start` they start from
    the most similar existing task (see sdp/transfer.py), and (`norm_adapters`, default: on for
    transfer only) the task gets its own LayerNorm scales and shifts (see sdp/denoiser.py).
    `encoder_hidden` > 0 adds a residual MLP to the new task's observation encoder (default:
    TRANSFER_ENCODER_HIDDEN for transfer, OWN_ACTION_ENCODER_HIDDEN for a continual stage of a task
    whose action dim is not the trunk's, none otherwise). `ffn_adapter` r > 0 gives the new task an
    always-on MLP d -> r -> d beside each layer's MoE (sdp/denoiser.py, FFNAdapter; default:
    `transfer_ffn_adapter(cfg)` for transfer (32 on the default model), none otherwise).
    `n_new_experts` sets the experts per layer that this continual or fft stage appends (default:
    `ModelConfig.n_new_experts`; sdp.stages.add_task). `own_trunk` (continual stages only) gives the
    new task its own copy of the trunk's attention, cond_encoder, embeddings and action projections,
    started from the shared ones and trained with its experts (sdp/denoiser.py, TaskTrunk): what fft
    moves, for the new task alone. `trunk_rank` r > 0 (continual and transfer stages) gives it a
    rank-r update of the shared attention and cond_encoder instead (sdp.nn.LowRankLinear, zero at
    start; default: TRANSFER_TRUNK_RANK for transfer, none otherwise): 8,448 r numbers on the
    default model.

    `on_checkpoint(step, policy)` runs with the EMA weights at every validation point, and with
    `checkpoint_every` > 0 also at step 0 and every that many steps (sdp.train.train).

    On an exception (including sdp.train.Cancelled) the caller should discard `policy`: it is
    half-trained, and nothing has been registered anywhere.
    """
    stage = Stage(stage)
    if ffn_adapter is not None and ffn_adapter < 0:  # set on the spec after its checks ran
        raise ValueError(f"ffn_adapter must be >= 0, got {ffn_adapter}")
    if own_trunk and stage is not Stage.CONTINUAL:
        raise ValueError(f"own_trunk applies to continual stages, not to {stage.value}")
    if trunk_rank is not None and trunk_rank < 0:
        raise ValueError(f"trunk_rank must be >= 0, got {trunk_rank}")
    if trunk_rank and stage not in (Stage.CONTINUAL, Stage.TRANSFER):
        raise ValueError(f"trunk_rank applies to continual and transfer stages, not to {stage.value}")
    if trunk_rank is None:
        trunk_rank = TRANSFER_TRUNK_RANK if stage is Stage.TRANSFER else 0
    if own_trunk and trunk_rank:
        raise ValueError("own_trunk (a full copy) and trunk_rank (a low-rank one) exclude each other")
    if norm_adapters is None:
        norm_adapters = stage is Stage.TRANSFER
    specs, train_sets, val_sets, norms = [], {}, {}, {}
    for name, d in demos.items():
        spec = task_spec_for(name, d, (obs_keys or {}).get(name), (envs or {}).get(name))
        hidden = encoder_hidden
        if hidden is None:
            other_arm = stage is Stage.CONTINUAL and spec.action_dim != policy.cfg.action_dim
            hidden = TRANSFER_ENCODER_HIDDEN if stage is Stage.TRANSFER else 0
            hidden = OWN_ACTION_ENCODER_HIDDEN if other_arm else hidden
        spec.encoder_hidden, spec.norm_adapters, spec.own_trunk = hidden, norm_adapters, own_trunk
        spec.trunk_rank = trunk_rank
        default_ffn = transfer_ffn_adapter(policy.cfg) if stage is Stage.TRANSFER else 0
        spec.ffn_adapter = default_ffn if ffn_adapter is None else ffn_adapter
        if spec.cameras and vision_temperature is not None:
            spec.vision_temperature = vision_temperature
        if spec.cameras and random_crop is not None:
            spec.random_crop = bool(random_crop)
        tr, va, norm = prepare(spec, d, policy.cfg, train_cfg.val_fraction, train_cfg.seed)
        specs.append(spec)
        train_sets[name], norms[name] = tr, norm
        if va is not None:
            val_sets[name] = va
    plan = add_task(
        policy,
        specs,
        stage,
        norms,
        new_expert_ids=new_expert_ids,
        seed=train_cfg.seed,
        replace=stage is not Stage.BASE,
        n_new_experts=n_new_experts,
    )
    if stage is Stage.TRANSFER and warm_start:
        name = plan.tasks[0]
        source = pick_source(policy, policy.tasks[name])
        if source is not None:
            warm_start_from(policy, name, source)
    if with_mi is None:
        with_mi = stage is not Stage.TRANSFER
    if stage is Stage.TRANSFER and train_cfg.transfer_lr is not None:
        train_cfg = replace(train_cfg, lr=train_cfg.transfer_lr)
    result = train(
        policy,
        train_sets,
        train_cfg,
        progress=progress,
        should_cancel=should_cancel,
        val_datasets=val_sets,
        on_checkpoint=on_checkpoint,
        with_mi=with_mi,
        checkpoint_every=checkpoint_every,
    )
    # Statistics, golden actions and artifacts are made on the CPU, where the registry re-checks the
    # golden actions and where serving runs: GPU kernels would not reproduce them bit for bit.
    policy.to("cpu")
    for name, ds in train_sets.items():
        compute_usage(policy, name, ds, seed=train_cfg.seed)
    outputs = export_stage(policy, stage.value, plan.tasks, plan.new_expert_ids)
    return StageResult(outputs=outputs, train=result, plan_expert_ids=plan.new_expert_ids)
