"""HierVLAPolicy: the thin LeRobot wrapper (stages, caching, queues) over the plain modules.

Two verbs: `forward(batch) -> (loss, logs)` for the current `config.stage`, and `select_action(batch)`.

Inference, per environment step t of an episode (all envs of a vector env step in lockstep):
    k = t mod skill_horizon
    k == 0: query the VLM -> z (cached for the whole horizon), drop any queued actions
    queue empty: waypoints = decoder(z, recent states, k) -> low-level chunk, keep n_action_steps actions
    pop one action
so a T-step episode makes exactly ceil(T / skill_horizon) VLM calls (counters `vlm_calls`,
`low_level_calls`, cumulative; `reset_counters()` zeroes them). The episode state (step, z, queue, history)
is kept per thread, so `lerobot-eval --env.max_parallel_tasks=N` (tasks in threads sharing this object)
gives every task its own.

Every state the modules see — current state, EEF history, future states — is the raw
`observation.state` mapped by `StateFeatures` (continuous rotation, normalised with statistics fitted on
the training data and saved with the policy). Training targets (future states, EEF history) come from
`StateTable`, gathered by `batch["index"]`; past an episode's end the robot rests at its final state.

The horizon in training mirrors inference: stage 1 treats the sample frame as a horizon start t0 and
supervises the decoder at a random step k (history ending at t0 + k); stage 2 treats the sample frame as
t = t0 + k with random k and takes z(t0) from the skill cache.
"""

from __future__ import annotations

import atexit
import threading
import time
import zlib
from contextlib import nullcontext

import torch
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

from .atomic_io import atomic_save_folder
from .configuration_hiervla import HierVLAConfig
from .ema import WeightAverage, saved_without_ema_field
from .future_states import StateTable
from .high_level import HighLevel
from .losses import (
    gather_across_processes,
    masked_flow_loss,
    trajectory_similarity,
    waypoint_losses,
    weighted_snn_loss,
)
from .low_level import LowLevelPolicy
from .skill_cache import SkillCache, load_skill_checkpoint, stop_decoding_side_camera
from .state_features import StateFeatures
from .telemetry import EpisodeState, EpisodeTelemetry
from .waypoint_decoder import WaypointDecoder

# Smallest displacement scale (state-feature units) in the trajectory similarity: a feature that never
# moves over a horizon in the data (a top-down hand's rotation) must not turn jitter into "different".
DISPLACEMENT_FLOOR = 0.05


class HierVLAPolicy(PreTrainedPolicy):
    config_class = HierVLAConfig
    name = "hiervla"

    def __init__(self, config: HierVLAConfig, dataset_stats=None, dataset_meta=None,
                 _weights_from_checkpoint: bool = False, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        # Every module sees the state as continuous, normalised features (B, F), F = S + 3 for LIBERO.
        self.state_features = StateFeatures(config.state_dim, config.eef_pose_dims, config.state_rotation)
        f, a = self.state_features.dim, config.action_dim
        # The VLM's pretrained weights are needed only when nothing else provides them: a HierVLA
        # checkpoint (from_pretrained) or the stage-1 checkpoint (stage 2) already holds them.
        load_weights = config.load_vlm_weights and not _weights_from_checkpoint and config.stage != "control"
        self.high_level = HighLevel(config, f, load_weights=load_weights)
        self.waypoint_decoder = WaypointDecoder(
            config.skill_dim, f, config.eef_history_length, config.waypoint_hidden_dim, config.waypoint_layers,
            config.skill_horizon,
        )
        self.low_level = LowLevelPolicy(config, f, a)
        self._dataset_meta = dataset_meta
        self._dataset_stats = dataset_stats
        self._state_table: StateTable | None = None
        self._displacement_scale: Tensor | None = None
        self._skill_cache: SkillCache | None = None
        if dataset_meta is not None and not _weights_from_checkpoint and config.stage != "control":
            # A fresh run fits the state features on its training data; checkpoints carry theirs.
            self.state_features.fit(self.state_table().states)
        if config.stage == "skill":
            self.low_level.requires_grad_(False)  # stage 1 never trains it (stage 2 builds its own)
        if config.stage == "control":
            if not _weights_from_checkpoint:
                load_skill_checkpoint(self, config.skill_checkpoint)
            self.high_level.freeze_all()
            if dataset_meta is not None and config.skill_from_cache:
                stop_decoding_side_camera(dataset_meta, config.side_camera_key)
        # Built after stage 1's decoder is loaded, so the average starts from it (a checkpoint overwrites both).
        self.weight_average = (WeightAverage({"waypoint_decoder": self.waypoint_decoder, "low_level": self.low_level},
                                             config.ema_decay) if config.ema_decay > 0 else None)
        self._compiled_denoiser = None
        self.telemetry = EpisodeTelemetry()
        self._episodes: dict[int, EpisodeState] = {}  # thread id -> that thread's episode
        self._counter_lock = threading.Lock()
        self.reset_counters()
        if self.telemetry.path:  # write episodes still running at exit too (lerobot-eval resets only
            # before an episode, so its last one ends here); the hook holds these two, not the policy
            atexit.register(self.telemetry.record_all, self._episodes)

    def __getstate__(self):  # a lock cannot be copied; a copy gets its own
        return {k: v for k, v in self.__dict__.items() if k != "_counter_lock"}

    def __setstate__(self, state):
        super().__setstate__(state)
        self._counter_lock = threading.Lock()

    # ------------------------------------------------------------------ LeRobot plumbing
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, strict: bool = True, **kwargs):
        """Load a HierVLA checkpoint. Strict by default: a missing or unexpected key is an error, since a
        silently random-initialised part would evaluate as a broken policy."""
        from lerobot.configs import PreTrainedConfig

        hub_kwargs = {k: kwargs[k] for k in ("force_download", "resume_download", "proxies", "token",
                                             "cache_dir", "local_files_only", "revision") if k in kwargs}
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
        if config.ema_decay > 0 and saved_without_ema_field(pretrained_name_or_path, **hub_kwargs):
            config.ema_decay = 0.0  # what it trained with; its weights hold no average to load or act with
        return super().from_pretrained(
            pretrained_name_or_path, config=config, strict=strict, _weights_from_checkpoint=True, **kwargs
        )

    def _save_pretrained(self, save_directory, state_dict=None) -> None:
        """LeRobot's save, made atomic per file: a save cut short leaves no truncated weights or config, and a
        strict load of a folder missing either fails instead of loading."""
        atomic_save_folder(save_directory, lambda scratch: super(HierVLAPolicy, self)._save_pretrained(
            scratch, state_dict=state_dict))

    def generate_model_card(self, *args, **kwargs):
        """LeRobot's card plus what a user of this policy needs: install, both stages, LIBERO eval."""
        from .model_card import hiervla_card_section

        card = super().generate_model_card(*args, **kwargs)
        card.text = card.text + hiervla_card_section(self.config)
        return card

    def get_optim_params(self):
        # Frozen parts (VLM towers; the whole high level in stage 2; the weight average) never reach the optimizer.
        return [p for p in self.parameters() if p.requires_grad]

    def update(self) -> None:
        """After each optimizer step (lerobot-train calls it): move the weight average, if there is one."""
        if self.weight_average is not None and self.training:
            self.weight_average.update()

    def acting_modules(self):
        """(waypoint decoder, low level) that select_action runs: the weight average's when there is one and
        config.act_with_ema, else the trained modules themselves."""
        if self.weight_average is not None and self.config.act_with_ema:
            return self.weight_average["waypoint_decoder"], self.weight_average["low_level"]
        return self.waypoint_decoder, self.low_level

    def reset(self):
        """Start a new episode (of the calling thread): forget its skill, step counter, queue and history;
        a skill query still running in the background for it is discarded."""
        finished = self._episodes.pop(threading.get_ident(), None)
        if finished is not None:
            if finished.pending is not None:
                finished.pending.cancel()  # not started: never runs; running: its result is dropped
            self.telemetry.record(finished)

    @property
    def episode(self) -> EpisodeState:
        """The calling thread's episode state (created at its first step)."""
        tid = threading.get_ident()
        state = self._episodes.get(tid)
        if state is None:
            state = self._episodes[tid] = EpisodeState(self.config.eef_history_length)
        return state

    def reset_counters(self):
        self.vlm_calls = 0
        self.low_level_calls = 0

    def _count(self, name: str) -> None:
        with self._counter_lock:
            setattr(self, name, getattr(self, name) + 1)
        episode = self.episode
        setattr(episode, name, getattr(episode, name) + 1)

    # ------------------------------------------------------------------ input checks
    def _check_batch(self, batch: dict, training: bool) -> None:
        cfg = self.config
        required = (cfg.wrist_camera_key, OBS_STATE)
        if not (training and cfg.skill_from_cache):
            required = (cfg.side_camera_key, *required)
        for key in required:
            if key not in batch:
                raise KeyError(
                    f"HierVLA batch is missing {key!r}; present: {sorted(k for k in batch if k.startswith('observation'))}. "
                    "Use --rename_map or --policy.side_camera_key/--policy.wrist_camera_key."
                )
        if OBS_LANGUAGE_TOKENS not in batch:
            raise KeyError(
                f"HierVLA batch has no {OBS_LANGUAGE_TOKENS!r}: pass it through the policy's preprocessor "
                "(make_pre_post_processors), which tokenises batch['task']."
            )
        if batch[OBS_STATE].shape[-1] != cfg.state_dim:
            raise ValueError(
                f"{OBS_STATE!r} has last dim {batch[OBS_STATE].shape[-1]}; this policy expects {cfg.state_dim}."
            )
        if training:
            if ACTION not in batch or batch[ACTION].shape[-1] != cfg.action_dim:
                got = None if ACTION not in batch else tuple(batch[ACTION].shape)
                raise ValueError(f"'action' must be (B, {cfg.chunk_size}, {cfg.action_dim}); got {got}.")
            if "index" not in batch:
                raise KeyError("training batches need 'index' (LeRobot datasets provide it) for future states.")

    # ------------------------------------------------------------------ training-time lookups
    @property
    def _device(self) -> torch.device:
        return self.state_features.center.device

    def state_table(self) -> StateTable:
        if self._state_table is None:
            if self._dataset_meta is None:
                raise RuntimeError(
                    "HierVLA's training losses need future states of the dataset: build the policy with "
                    "dataset_meta (lerobot-train's make_policy passes it)."
                )
            self._state_table = StateTable.from_metadata(self._dataset_meta)
        return self._state_table

    def _lookup(self, index: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
        """State features at index + offsets (clamped to the episode): (B, K, F), in_episode (B, K)."""
        raw, valid = self.state_table().gather(index, offsets)
        return self.state_features(raw), valid.to(self._device)

    def _history_offsets(self, k: Tensor) -> Tensor:
        h = self.config.eef_history_length
        return k[:, None].cpu() + torch.arange(-h + 1, 1)[None]  # (B, h)

    # ------------------------------------------------------------------ losses
    def _images(self, batch) -> list[Tensor]:
        return [batch[self.config.side_camera_key], batch[self.config.wrist_camera_key]]

    def _skill(self, batch) -> Tensor:
        return self.high_level(
            self._images(batch), batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK],
            self.state_features(batch[OBS_STATE]),
        )

    def future_similarity(self, index: Tensor) -> Tensor:
        """w_ij of the SNN loss for frames `index` (B,): (B, B).

        Each future spans the whole skill horizon; past its episode's end the robot rests at the final
        state (the table clamps), so a resting sample resembles other resting samples, not moving ones.
        """
        horizon = self.config.skill_horizon
        states, _ = self._lookup(index, torch.arange(0, horizon + 1))  # (B, 1 + H, F): now, then the future
        current, future = states[:, :1], states[:, 1:]
        if self._displacement_scale is None:  # training-only statistic of this run's data
            self._displacement_scale = self.state_table().displacement_rms(
                self.state_features, horizon, DISPLACEMENT_FLOOR)
        return trajectory_similarity(future - current, self.config.traj_similarity_bandwidth,
                                     self._displacement_scale.to(future.device))

    def _skill_space_losses(self, batch, z: Tensor) -> dict[str, Tensor]:
        """SNN over future-trajectory similarity + waypoint losses at a random low-level step k."""
        cfg, idx = self.config, batch["index"]
        # The SNN compares each sample with the whole global batch (all processes' samples), so N processes
        # with batch B optimise what one process with batch N*B does.
        (z_all, idx_all), mine = gather_across_processes(z, idx.to(z.device))
        weights = self.future_similarity(idx_all.cpu())  # (B_all, B_all)
        k = torch.randint(0, cfg.skill_horizon, (z.shape[0],))
        history, _ = self._lookup(idx, self._history_offsets(k))  # (B, h, F) ending at t0 + k
        targets, _ = self._lookup(idx, torch.tensor(cfg.waypoint_query_times))  # (B, Q, F) at t0 + q
        pred = self.waypoint_decoder(z, history, k.to(z.device), cfg.waypoint_query_times)
        pose, grip = waypoint_losses(pred, targets, self.state_features.pose_dims)
        off_diagonal = ~torch.eye(len(weights), dtype=torch.bool, device=weights.device)
        return {"snn_loss": weighted_snn_loss(z_all, weights.to(z.device), cfg.snn_temperature, anchors=mine),
                "waypoint_pose_loss": pose,
                "waypoint_gripper_loss": grip,
                "traj_similarity_mean": weights[off_diagonal].mean() if len(weights) > 1 else weights.mean()}

    def control_decoder_inputs(self, batch, z: Tensor, k: Tensor) -> dict:
        """What the waypoint decoder sees for training frame t = t0 + k: the same as select_action's."""
        history, _ = self._lookup(batch["index"], self._history_offsets(torch.zeros_like(k)))  # (B, h, F)
        return {"z": z, "history": history, "k": k.to(z.device), "query_times": self.config.waypoint_query_times}

    def _control_losses(self, batch, z: Tensor, k: Tensor) -> dict[str, Tensor]:
        """Flow loss at frame t = t0 + k, conditioned on decoder waypoints; waypoints supervised too."""
        cfg = self.config
        inputs = self.control_decoder_inputs(batch, z, k)
        q = torch.tensor(cfg.waypoint_query_times)
        targets, _ = self._lookup(batch["index"], q[None] - k[:, None].cpu())  # (B, Q, F) at t0 + q
        waypoints = self.waypoint_decoder(**inputs)
        pose, grip = waypoint_losses(waypoints, targets, self.state_features.pose_dims)
        current = inputs["history"][:, -1]  # (B, F): the state features of frame t
        cond = self.low_level.condition(batch[cfg.wrist_camera_key], current, inputs["k"], waypoints, z=z)
        pad = batch.get("action_is_pad")
        v_pred, v_target = self.low_level.loss_terms(cond, batch[ACTION], pad)
        flow = masked_flow_loss(v_pred, v_target, pad)
        return {"flow_loss": flow, "waypoint_pose_loss": pose, "waypoint_gripper_loss": grip}

    def sample_control_k(self, index: Tensor) -> Tensor:
        """k of each stage-2 sample: uniform in 0..min(steps into its episode, H - 1). (B,) -> (B,)"""
        into_episode = self.state_table().steps_into_episode(index)  # (B,)
        k_max = torch.clamp(into_episode, max=self.config.skill_horizon - 1)
        return (torch.rand(len(index)) * (k_max + 1).float()).long()

    def _control_skill(self, batch) -> tuple[Tensor, Tensor]:
        """z of each sample's horizon start t0 = t - k (from the skill cache), and k, for stage 2."""
        if self._skill_cache is None:
            self._skill_cache = SkillCache.build_or_load(self, self._dataset_meta, self._dataset_stats)
        idx = batch["index"]
        k = self.sample_control_k(idx)
        return self._skill_cache.lookup(idx.cpu() - k, self.state_table()).to(self._device), k

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if reduction != "mean":
            raise ValueError(f"HierVLA's batch-level SNN loss supports reduction='mean' only, got {reduction!r}.")
        self._check_batch(batch, training=True)
        cfg = self.config
        if not bool(self.state_features.fitted):
            if cfg.stage == "control":
                raise RuntimeError("the stage-1 checkpoint has no fitted state features; retrain stage 1.")
            self.state_features.fit(self.state_table().states)
        terms: dict[str, Tensor] = {}
        if cfg.stage == "skill":
            terms.update(self._skill_space_losses(batch, self._skill(batch)))
        elif cfg.stage == "control":
            z, k = self._control_skill(batch)
            terms.update(self._control_losses(batch, z, k))
        else:  # joint (skill_horizon = 1, so k = 0 is every step): gradients reach the high level through z
            z = self._skill(batch)
            skill = self._skill_space_losses(batch, z)
            control = self._control_losses(batch, z, torch.zeros(z.shape[0], dtype=torch.long))
            terms["snn_loss"], terms["traj_similarity_mean"] = skill["snn_loss"], skill["traj_similarity_mean"]
            terms["flow_loss"] = control["flow_loss"]
            terms["waypoint_pose_loss"] = (skill["waypoint_pose_loss"] + control["waypoint_pose_loss"]) / 2
            terms["waypoint_gripper_loss"] = (skill["waypoint_gripper_loss"] + control["waypoint_gripper_loss"]) / 2
        weights = {"snn_loss": cfg.snn_loss_weight, "waypoint_pose_loss": cfg.waypoint_pose_loss_weight,
                   "waypoint_gripper_loss": cfg.waypoint_gripper_loss_weight, "flow_loss": cfg.flow_loss_weight}
        loss = sum(weights[name] * value for name, value in terms.items() if name in weights)
        logs = {name: float(value.detach()) for name, value in terms.items()}
        logs["loss"] = float(loss.detach())
        return loss, logs

    # ------------------------------------------------------------------ inference
    def _vlm_context(self):
        if self.config.inference_dtype == "bfloat16":
            return torch.autocast(device_type=self._device.type, dtype=torch.bfloat16)
        return nullcontext()

    def _query_skill(self, batch) -> Tensor:
        z = self._compute_skill(batch)
        self._count("vlm_calls")
        return z

    def _compute_skill(self, batch) -> Tensor:
        with torch.inference_mode(), self._vlm_context():
            return self._skill(batch).float()

    def _prefetch_skill(self, batch) -> None:
        """Start the next horizon's skill query in the background, on a copy of this observation, in a thread
        that ends with the query. A thread kept for the next query keeps its OpenMP team alive, and with more
        OpenMP threads than cores every later low-level call on the control thread ran 2-3x slower (2-core
        CPU: 38 -> 110 ms), the query long finished."""
        from concurrent.futures import ThreadPoolExecutor

        obs = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()}
        # On a GPU the query runs on a stream of its own, after the copy above (queued on this thread's
        # stream), so the low level's kernels keep running beside it.
        copied = _record_event(self._device)
        worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hiervla-skill")
        self.episode.pending = worker.submit(self._compute_skill_on_side_stream, obs, copied)
        worker.shutdown(wait=False)  # its thread exits once the query is done

    def _compute_skill_on_side_stream(self, batch, ready) -> tuple[Tensor, object]:
        """(z, event when z is ready) for a prefetch; on a CPU (no streams) the event is None."""
        if ready is None:
            return self._compute_skill(batch), None
        stream = torch.cuda.Stream(device=self._device)
        stream.wait_event(ready)
        with torch.cuda.stream(stream):
            for v in batch.values():
                if torch.is_tensor(v) and v.is_cuda:
                    v.record_stream(stream)  # allocated on the control stream, read here
            z = self._compute_skill(batch)
            done = _record_event(self._device)
        return z, done

    def _take_prefetched(self, pending) -> Tensor:
        z, done = pending.result()  # an error in the background is raised here, in the caller
        if done is not None:
            stream = torch.cuda.current_stream(self._device)
            stream.wait_event(done)
            z.record_stream(stream)
        return z

    def _denoiser(self):
        if self.config.compile_low_level and self._compiled_denoiser is None:
            denoiser = self.acting_modules()[1].denoiser
            step = denoiser.forward_cached if denoiser.attention == "prefix" else denoiser  # what each Euler step runs
            self._compiled_denoiser = torch.compile(step, mode=self.config.compile_mode)
        return self._compiled_denoiser  # None: the low level runs its own denoiser

    def _low_level_chunk(self, batch, k: int) -> Tensor:
        """One low-level call at step k of the horizon. Returns (B, chunk, A) normalised actions."""
        episode = self.episode
        history = torch.stack(list(episode.history), dim=1)  # (B, h, F) state features, oldest first
        state = history[:, -1]  # (B, F): the current step's
        k_t = torch.full((state.shape[0],), k, dtype=torch.long, device=state.device)
        decoder, low_level = self.acting_modules()
        waypoints = (decoder(episode.z, history, k_t, self.config.waypoint_query_times)
                     if low_level.uses_waypoints else None)  # the skill-conditioned ablation never reads them
        cond = low_level.condition(batch[self.config.wrist_camera_key], state, k_t, waypoints, z=episode.z)
        if episode.noise is None:  # seeded by the run's seed and the episode's first state: the same
            # actions whether tasks run one after another or in parallel threads
            seed = (torch.initial_seed() * 1_000_003 + zlib.crc32(history[:, 0].cpu().numpy().tobytes())) % 2**63
            episode.noise = torch.Generator(device=state.device).manual_seed(seed)
        noise = torch.randn((state.shape[0], self.config.chunk_size, self.config.action_dim), device=state.device,
                            dtype=cond.dtype, generator=episode.noise)
        chunk = low_level.sample(cond, noise=noise, denoiser=self._denoiser())
        self._count("low_level_calls")
        return chunk

    def _record_state(self, raw_state: Tensor) -> None:
        """Append the current state's features to the EEF history; at an episode start the past is the
        present (as training clamps the history to the episode's first frame)."""
        state = self.state_features(raw_state)  # (B, F)
        history = self.episode.history
        if history and history[-1].shape[0] != state.shape[0]:
            raise ValueError("batch size changed within an episode; call policy.reset() between episodes.")
        if not history:
            history.extend([state] * self.config.eef_history_length)
        else:
            history.append(state)

    def _observe(self, batch) -> int:
        """Record the state, query the VLM at a horizon start; returns k (step within the horizon)."""
        self._record_state(batch[OBS_STATE])
        episode = self.episode
        horizon, prefetch = self.config.skill_horizon, self.config.skill_prefetch_steps
        k = episode.step % horizon
        if k == 0:
            if episode.pending is not None:  # prefetched K steps ago; waits only if it is still running
                pending, episode.pending = episode.pending, None
                episode.z = self._take_prefetched(pending)
                self._count("vlm_calls")
            else:
                episode.z = self._query_skill(batch)
            episode.queue.clear()  # a new skill: actions planned for the old one are dropped
        if prefetch and k == horizon - prefetch:
            self._prefetch_skill(batch)
        return k

    @torch.inference_mode()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The low level's action chunk for the current step (B, chunk, A); advances nothing."""
        self._check_batch(batch, training=False)
        episode = self.episode
        if episode.z is None:
            episode.z = self._query_skill(batch)
        if not episode.history:
            self._record_state(batch[OBS_STATE])
        return self._low_level_chunk(batch, episode.step % self.config.skill_horizon)

    @torch.inference_mode()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        start = time.perf_counter()
        self._check_batch(batch, training=False)
        k = self._observe(batch)
        episode = self.episode
        if not episode.queue:
            chunk = self._low_level_chunk(batch, k)  # (B, T, A)
            episode.queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))  # n x (B, A)
        action = episode.queue.popleft()
        episode.step += 1
        if action.is_cuda:  # kernels run asynchronously: the step ends when its action exists
            torch.cuda.synchronize(action.device)
        episode.latencies.append(time.perf_counter() - start)
        return action


def _record_event(device: torch.device):
    """A CUDA event recorded on the calling thread's current stream (None on a CPU)."""
    if device.type != "cuda":
        return None
    event = torch.cuda.Event()
    event.record(torch.cuda.current_stream(device))
    return event
