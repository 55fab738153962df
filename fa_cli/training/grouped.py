"""PPO for K seeds of one condition in one process: SB3's algorithm, the seeds' updates batched.

K jobs whose configs differ only in the seed are K SB3 ``PPO`` objects here, each with its own
env, rollout buffer, callbacks, logger, optimizer and RNG streams. :class:`GroupedPPO` drives them
together, mirroring SB3's ``OnPolicyAlgorithm.learn``, ``collect_rollouts`` and ``PPO.train``
step for step:

- **Rollouts.** Each rollout step, the seeds take turns: a seed's vec env steps with its
  actions and its rollout runs on to its next actions, under its RNG streams (fa's vec envs are
  in-process, so turns lose nothing to stepping them apart); each seed's policy call,
  callbacks, buffer and bootstrapping are SB3's own code paths.
- **Updates.** At each update the K policies' parameters and fused-Adam states are stacked
  into tensors with a leading seed dimension (:class:`StackedPolicies`). Each minibatch is one
  forward for all K (``torch.func.vmap`` over the policy with the stacked tensors in its
  parameters' places where its ops allow it, else one call per seed with its slices of the
  stacked tensors in their places), one backward of the
  sum of the K losses (the seeds' graphs are disjoint, so each seed gets exactly its own
  gradient), each seed's own global gradient-norm clip (``clip_grad_norm_``'s formula per seed),
  and one call of torch's fused Adam kernel over the stacked tensors (Adam is elementwise, so
  this is each seed's own Adam step). After the update the weights and Adam states are written
  back into each seed's policy and optimizer, so between updates every seed is a plain SB3
  ``PPO`` (evaluation, checkpoints and resume are untouched).
- **Per seed, as SB3 does for one:** advantage normalisation per minibatch, learning rate and
  clip range from each seed's own progress, ``target_kl`` early stop, Adam step counts, and the
  ``train/*`` values in each seed's logger.
- **RNG streams.** Each seed has its own Python, NumPy and torch RNG states (:class:`SeedStreams`);
  they are the process's global states only while that seed's code runs (its policy samples
  actions, its buffer draws the minibatch order, its envs step), so each seed draws exactly
  what it would draw alone.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.utils import explained_variance, obs_as_tensor
from torch import nn


class GroupError(ValueError):
    """The models given cannot be trained as one group (different configs, an unsupported optimizer)."""


# --- per-seed RNG streams ---------------------------------------------------------------------


class SeedStreams:
    """One seed's Python, NumPy and torch RNG states, swapped into the process while its code runs.

    SB3 draws from the global RNGs (action samples from torch's, the minibatch order from
    NumPy's); a seed's states are taken when it is added to a group (right after its model was
    built and seeded, or restored) and carried from one of its turns to the next, so its draws
    are the ones it would make training alone.
    """

    def __init__(self) -> None:
        self.python = random.getstate()
        self.numpy = np.random.get_state()
        self.torch = torch.get_rng_state()

    @contextmanager
    def active(self) -> Iterator[None]:
        """Make these the global RNG states; keep what they became on the way out."""
        random.setstate(self.python)
        np.random.set_state(self.numpy)
        torch.set_rng_state(self.torch)
        try:
            yield
        finally:
            self.python = random.getstate()
            self.numpy = np.random.get_state()
            self.torch = torch.get_rng_state()


# --- one seed of a group -----------------------------------------------------------------------


@dataclass
class Seed:
    """One seed of a group: its model (with its env), its callback and its RNG streams.

    :param model: an SB3 ``PPO`` bound to this seed's vec env
    :param callback: its callback (SB3's ``learn`` callback), or None
    :param streams: its RNG streams; taken from the global states when not given
    :param on_gradients: gets its gradients after each backward, before the clip, in the order of
        ``policy.named_parameters()`` (what a hook on its own parameters would see training alone)
    """

    model: PPO
    callback: BaseCallback | None = None
    streams: SeedStreams = field(default_factory=SeedStreams)
    on_gradients: Callable[[list[torch.Tensor | None]], None] | None = None
    target: int = 0  # num_timesteps this seed trains to in the current learn()
    _callback: BaseCallback | None = None  # SB3's wrapped callback (_setup_learn)


def _collect_rollout(model: PPO, callback: BaseCallback) -> Generator[np.ndarray, tuple, bool]:
    """SB3's ``OnPolicyAlgorithm.collect_rollouts`` for one seed, as a generator.

    It yields each step's clipped actions and is sent the env's ``(obs, rewards, dones, infos)``
    back, so that a group steps its seeds' envs in turns; everything else is SB3's code, in
    SB3's order. Returns False where a callback stopped training, as SB3's does.
    """
    env, rollout_buffer, n_rollout_steps = model.env, model.rollout_buffer, model.n_steps
    assert model._last_obs is not None, "No previous observation was provided"
    model.policy.set_training_mode(False)
    n_steps = 0
    rollout_buffer.reset()
    if model.use_sde:
        model.policy.reset_noise(env.num_envs)
    callback.on_rollout_start()
    while n_steps < n_rollout_steps:
        if model.use_sde and model.sde_sample_freq > 0 and n_steps % model.sde_sample_freq == 0:
            model.policy.reset_noise(env.num_envs)
        with torch.no_grad():
            obs_tensor = obs_as_tensor(model._last_obs, model.device)
            actions, values, log_probs = model.policy(obs_tensor)
        actions = actions.cpu().numpy()
        clipped_actions = actions
        if isinstance(model.action_space, spaces.Box):
            if model.policy.squash_output:
                clipped_actions = model.policy.unscale_action(clipped_actions)
            else:
                clipped_actions = np.clip(actions, model.action_space.low, model.action_space.high)
        new_obs, rewards, dones, infos = yield clipped_actions
        model.num_timesteps += env.num_envs
        callback.update_locals(locals())
        if not callback.on_step():
            return False
        model._update_info_buffer(infos, dones)
        n_steps += 1
        if isinstance(model.action_space, spaces.Discrete):
            actions = actions.reshape(-1, 1)
        for idx, done in enumerate(dones):
            if done and infos[idx].get("terminal_observation") is not None and infos[idx].get("TimeLimit.truncated", False):
                terminal_obs = model.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                with torch.no_grad():
                    terminal_value = model.policy.predict_values(terminal_obs)[0]
                rewards[idx] += model.gamma * terminal_value
        rollout_buffer.add(model._last_obs, actions, rewards, model._last_episode_starts, values, log_probs)
        model._last_obs = new_obs
        model._last_episode_starts = dones
    with torch.no_grad():
        values = model.policy.predict_values(obs_as_tensor(new_obs, model.device))
    rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
    callback.update_locals(locals())
    callback.on_rollout_end()
    return True


# --- the stacked policies ----------------------------------------------------------------------


def vmappable(policy: nn.Module) -> bool:
    """Whether ``torch.func.vmap`` can run the policy's training forward.

    SB3's own layers can; fa's attention extractors are hand-written autograd functions and C
    kernels, which it cannot, so those policies run one call per seed.
    """
    extractors = [getattr(policy, n, None) for n in ("features_extractor", "pi_features_extractor", "vf_features_extractor")]
    return all(e is None or type(e) is FlattenExtractor for e in extractors)


@contextmanager
def _no_distribution_checks() -> Iterator[None]:
    # torch.distributions check their arguments with data-dependent branches, which vmap cannot
    # trace; the checks never change a value.
    before = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        torch.distributions.Distribution.set_default_validate_args(before)


class StackedPolicies:
    """K policies' parameters and fused-Adam states as tensors with a leading seed dimension.

    :param models: K PPO models of one condition (same policy class, shapes and optimizer)
    """

    def __init__(self, models: Sequence[PPO]) -> None:
        self.models = list(models)
        self.k = len(self.models)
        first = self.models[0].policy
        self.names = [n for n, _ in first.named_parameters()]
        # Where each parameter and buffer sits, once per module: SB3 registers a shared extractor
        # twice (features_extractor, pi_features_extractor), which torch.func.functional_call
        # does not restore correctly, so the swap is done here, each module's slot once.
        index = {id(p): i for i, (_, p) in enumerate(first.named_parameters())}
        self._slots = [(module, attr, index[id(p)]) for module in first.modules()
                       for attr, p in module._parameters.items() if p is not None]
        self.buffer_names = [n for n, _ in first.named_buffers()]
        buffer_index = {id(b): i for i, (_, b) in enumerate(first.named_buffers())}
        self._buffer_slots = [(module, attr, buffer_index[id(b)]) for module in first.modules()
                              for attr, b in module._buffers.items() if b is not None]
        self._policy = first
        self._policy_params = [dict(m.policy.named_parameters()) for m in self.models]
        self.vmap = vmappable(first)
        with torch.no_grad():
            self.params = [torch.stack([p[n].detach() for p in self._policy_params]).requires_grad_() for n in self.names]
            self.buffers = [torch.stack([dict(m.policy.named_buffers())[n] for m in self.models]) for n in self.buffer_names]
        self.group = _adam_settings(self.models)
        self.exp_avg, self.exp_avg_sq, self.steps = self._adam_state()

    def _adam_state(self) -> tuple[list[torch.Tensor], list[torch.Tensor], list[list[float]]]:
        """Stacked exp_avg and exp_avg_sq, and the step count per parameter and seed (0: no state yet)."""
        exp_avg, exp_avg_sq, steps = [], [], []
        for name in self.names:
            avg, sq, counts = [], [], []
            for k, model in enumerate(self.models):
                p = self._policy_params[k][name]
                s = model.policy.optimizer.state.get(p)
                avg.append(s["exp_avg"] if s else torch.zeros_like(p))
                sq.append(s["exp_avg_sq"] if s else torch.zeros_like(p))
                counts.append(float(s["step"]) if s else 0.0)
            with torch.no_grad():
                exp_avg.append(torch.stack(avg).contiguous())
                exp_avg_sq.append(torch.stack(sq).contiguous())
            steps.append(counts)
        return exp_avg, exp_avg_sq, steps

    def evaluate_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Each seed's ``evaluate_actions`` on its own minibatch.

        :param obs: (K, batch, ...) observations
        :param actions: (K, batch, ...) actions
        :return: values (K, batch), log-probabilities (K, batch) and entropies (K, batch) or None
        """
        if self.vmap:
            def one(params: list[torch.Tensor], buffers: list[torch.Tensor], o: torch.Tensor, a: torch.Tensor) -> Any:
                values, log_prob, entropy = self._call(params, buffers, o, a)
                return values.flatten(), log_prob, entropy

            with _no_distribution_checks():
                return torch.func.vmap(one)(self.params, self.buffers, obs, actions)
        outs = []
        for k in range(self.k):
            values, log_prob, entropy = self._call([p[k] for p in self.params], [b[k] for b in self.buffers],
                                                   obs[k], actions[k])
            outs.append((values.flatten(), log_prob, entropy))
        values = torch.stack([o[0] for o in outs])
        log_prob = torch.stack([o[1] for o in outs])
        entropy = None if outs[0][2] is None else torch.stack([o[2] for o in outs])
        return values, log_prob, entropy

    def _call(self, params: list[torch.Tensor], buffers: list[torch.Tensor], obs: torch.Tensor, actions: torch.Tensor) -> Any:
        """The first policy's ``evaluate_actions`` with ``params`` and ``buffers`` in its modules' slots."""
        originals = [module._parameters[attr] for module, attr, _ in self._slots]
        original_buffers = [module._buffers[attr] for module, attr, _ in self._buffer_slots]
        try:
            for module, attr, i in self._slots:
                module._parameters[attr] = params[i]
            for module, attr, i in self._buffer_slots:
                module._buffers[attr] = buffers[i]
            return self._policy.evaluate_actions(obs, actions)
        finally:
            for (module, attr, _), original in zip(self._slots, originals, strict=True):
                module._parameters[attr] = original
            for (module, attr, _), original in zip(self._buffer_slots, original_buffers, strict=True):
                module._buffers[attr] = original

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def clip_grad_norm(self, max_norm: float) -> None:
        """Each seed's own ``clip_grad_norm_(policy.parameters(), max_norm)``: one factor per seed,
        min(1, max_norm / (its global norm + 1e-6)), from the norms of its own gradients."""
        grads = [p.grad for p in self.params if p.grad is not None]
        if not grads:
            return
        norms = torch.stack([torch.linalg.vector_norm(g.reshape(self.k, -1), dim=1) for g in grads])  # (params, K)
        total = torch.linalg.vector_norm(norms, dim=0)
        factor = torch.clamp(max_norm / (total + 1e-6), max=1.0)
        for g in grads:
            g.mul_(factor.view(self.k, *([1] * (g.dim() - 1))))

    def adam_step(self, lrs: Sequence[float], active: Sequence[bool]) -> None:
        """Each active seed's fused-Adam step (the kernel of torch's ``Adam(fused=True)``), on the
        parameters that have a gradient (as torch's Adam skips the others): one call over the
        stacked tensors where all seeds step with one learning rate and equal step counts, else
        one call per seed on its slices."""
        seeds = [k for k in range(self.k) if active[k]]
        have = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not seeds or not have:
            return
        for i in have:
            for k in seeds:
                self.steps[i][k] += 1.0
        with torch.no_grad():
            if len(seeds) == self.k and len({lrs[k] for k in seeds}) == 1 and all(len(set(self.steps[i])) == 1 for i in have):
                self._fused([self.params[i] for i in have], [self.params[i].grad for i in have],
                            [self.exp_avg[i] for i in have], [self.exp_avg_sq[i] for i in have],
                            [self.steps[i][0] for i in have], lrs[0])
                return
            for k in seeds:
                self._fused([self.params[i][k] for i in have], [self.params[i].grad[k] for i in have],
                            [self.exp_avg[i][k] for i in have], [self.exp_avg_sq[i][k] for i in have],
                            [self.steps[i][k] for i in have], lrs[k])

    def _fused(self, params: list[torch.Tensor], grads: list[torch.Tensor], exp_avg: list[torch.Tensor],
               exp_avg_sq: list[torch.Tensor], steps: list[float], lr: float) -> None:
        g = self.group
        beta1, beta2 = g["betas"]
        # torch.optim.Adam(fused=True) keeps each parameter's step as a float32 tensor, increments
        # it, then runs this kernel, which reads it for the bias corrections.
        torch._fused_adam_(
            params, grads, exp_avg, exp_avg_sq, [], [torch.tensor(s, dtype=torch.float32) for s in steps],
            amsgrad=False, lr=lr, beta1=beta1, beta2=beta2, weight_decay=g["weight_decay"], eps=g["eps"],
            maximize=g["maximize"], grad_scale=None, found_inf=None,
        )

    def write_back(self) -> None:
        """Put each seed's weights and Adam state back into its policy and optimizer."""
        with torch.no_grad():
            for k, model in enumerate(self.models):
                optimizer = model.policy.optimizer
                for i, name in enumerate(self.names):
                    p = self._policy_params[k][name]
                    p.copy_(self.params[i][k])
                    if self.steps[i][k] == 0.0:
                        continue
                    state = optimizer.state[p]
                    if not state:
                        state["step"] = torch.zeros((), dtype=torch.float32)
                        state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                        state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["step"].fill_(self.steps[i][k])
                    state["exp_avg"].copy_(self.exp_avg[i][k])
                    state["exp_avg_sq"].copy_(self.exp_avg_sq[i][k])


def _adam_settings(models: Sequence[PPO]) -> dict[str, Any]:
    """The one param group's Adam settings, the same for every seed; refuses what the fused step does not mirror."""
    settings = None
    for model in models:
        optimizer = model.policy.optimizer
        if type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1:
            raise GroupError("the grouped engine needs each policy's optimizer to be one torch Adam param group")
        group = optimizer.param_groups[0]
        if not group.get("fused") or group.get("amsgrad") or group.get("capturable") or group.get("differentiable"):
            raise GroupError("the grouped engine needs fused Adam without amsgrad (fa's default optimizer)")
        mine = {k: group[k] for k in ("betas", "eps", "weight_decay", "maximize")}
        if settings is None:
            settings = mine
        elif mine != settings:
            raise GroupError("the seeds' Adam settings differ")
    assert settings is not None
    return settings


# --- the engine --------------------------------------------------------------------------------

# PPO attributes every seed of a group must share: its shapes and its update.
SHARED = ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "ent_coef", "vf_coef", "max_grad_norm",
          "normalize_advantage", "target_kl", "use_sde")


class GroupedPPO:
    """Train K SB3 PPO models of one condition together (see the module's docstring).

    :param seeds: the group's seeds, each a :class:`Seed` (model, callback, RNG streams)
    :raises GroupError: the models differ in anything but their seed and weights
    """

    def __init__(self, seeds: Sequence[Seed]) -> None:
        if not seeds:
            raise GroupError("a group needs at least one model")
        self.seeds = list(seeds)
        first = self.seeds[0].model
        for seed in self.seeds[1:]:
            for name in SHARED:
                if getattr(seed.model, name) != getattr(first, name):
                    raise GroupError(f"the models differ in {name}")
            if type(seed.model.policy) is not type(first.policy) or [p.shape for p in seed.model.policy.parameters()] != [
                p.shape for p in first.policy.parameters()
            ]:
                raise GroupError("the models' policies differ")
        _adam_settings([s.model for s in self.seeds])

    # -- SB3's OnPolicyAlgorithm.learn, for all seeds ---------------------------------------

    def learn(self, targets: Sequence[int], *, reset_num_timesteps: bool = False) -> list[bool]:
        """Train each seed until its ``num_timesteps`` reaches its target (``learn(target -
        num_timesteps, reset_num_timesteps=False)`` for each, as fa's jobs call SB3).

        A seed stops where SB3's learn would stop it: at its target, or when its callback returns
        False; the others go on. Returns, per seed, whether its callbacks let it train to the end.

        :param targets: per seed, the step to train to
        :param reset_num_timesteps: SB3's argument of the same name, for every seed
        """
        running: list[Seed] = []
        completed = [True] * len(self.seeds)
        for seed, target in zip(self.seeds, targets, strict=True):
            model = seed.model
            with seed.streams.active():
                seed.target, seed._callback = model._setup_learn(
                    target - (0 if reset_num_timesteps else model.num_timesteps), seed.callback,
                    reset_num_timesteps, "PPO", False,
                )
                seed._callback.on_training_start(locals(), globals())
            running.append(seed)
        while running:
            # A seed leaves the loop where SB3's learn would end: at its target, or stopped by its
            # callback mid-rollout; its on_training_end comes then, as SB3's does.
            leaving = [s for s in running if s.model.num_timesteps >= s.target]
            running = [s for s in running if s.model.num_timesteps < s.target]
            if running:
                finished = self._collect(running)
                for seed in running:
                    if not finished[id(seed)]:
                        completed[self.seeds.index(seed)] = False
                        leaving.append(seed)
                running = [s for s in running if finished[id(s)]]
            for seed in leaving:
                with seed.streams.active():
                    seed._callback.on_training_end()
            for seed in running:
                seed.model._update_current_progress_remaining(seed.model.num_timesteps, seed.target)
            if running:
                self.train(running)
        return completed

    def _collect(self, seeds: Sequence[Seed]) -> dict[int, bool]:
        """One rollout for each seed, turn by turn: each turn steps a seed's envs with its actions
        and runs its rollout on to its next actions, under its RNG streams (one swap a turn: the
        swap costs more than the policy's forward); per seed, whether it may go on."""
        results: dict[int, bool] = {}
        pending: dict[int, tuple[Seed, Generator[np.ndarray, tuple, bool], np.ndarray]] = {}
        for seed in seeds:
            with seed.streams.active():
                generator = _collect_rollout(seed.model, seed._callback)
                pending[id(seed)] = (seed, generator, next(generator))
        while pending:
            for key, (seed, generator, actions) in list(pending.items()):
                with seed.streams.active():
                    try:
                        pending[key] = (seed, generator, generator.send(seed.model.env.step(actions)))
                    except StopIteration as end:
                        results[key] = bool(end.value)
                        del pending[key]
        return results

    # -- SB3's PPO.train, for all seeds at once ---------------------------------------------

    def train(self, seeds: Sequence[Seed]) -> None:
        """One PPO update of each seed on its rollout buffer (SB3's ``PPO.train``), the
        minibatches of all seeds in one forward, backward and optimizer step."""
        models = [s.model for s in seeds]
        first, k = models[0], len(models)
        for model in models:
            model.policy.set_training_mode(True)
            model._update_learning_rate(model.policy.optimizer)
        lrs = [m.policy.optimizer.param_groups[0]["lr"] for m in models]
        clip_ranges = [m.clip_range(m._current_progress_remaining) for m in models]
        clip_range = torch.tensor([float(c) for c in clip_ranges]).view(k, 1)
        clip_ranges_vf = clip_range_vf = None
        if first.clip_range_vf is not None:
            clip_ranges_vf = [m.clip_range_vf(m._current_progress_remaining) for m in models]
            clip_range_vf = torch.tensor([float(c) for c in clip_ranges_vf]).view(k, 1)
        stacked = StackedPolicies(models)
        discrete = isinstance(first.action_space, spaces.Discrete)
        # Per minibatch: which seeds took part (were still training when it began), and their
        # (K,) values of what SB3 logs; SB3 keeps a minibatch's values before its KL check.
        rows: list[tuple[list[bool], int, torch.Tensor]] = []
        active = [True] * k
        for epoch in range(first.n_epochs):
            batches = []
            for seed in seeds:
                with seed.streams.active():  # SB3 draws the minibatch order from NumPy's global RNG
                    batches.append(_peeked(seed.model.rollout_buffer.get(first.batch_size)))
            for datas in zip(*batches, strict=True):
                actions = torch.stack([d.actions for d in datas])
                if discrete:
                    actions = actions.long().flatten(1)
                values, log_prob, entropy = stacked.evaluate_actions(_stack_obs([d.observations for d in datas]), actions)
                advantages = torch.stack([d.advantages for d in datas])
                if first.normalize_advantage and advantages.shape[1] > 1:
                    advantages = (advantages - advantages.mean(dim=1, keepdim=True)) / (advantages.std(dim=1, keepdim=True) + 1e-8)
                old_log_prob = torch.stack([d.old_log_prob for d in datas])
                ratio = torch.exp(log_prob - old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -torch.min(policy_loss_1, policy_loss_2).mean(dim=1)
                clip_fraction = torch.mean((torch.abs(ratio - 1) > clip_range).float(), dim=1)
                if clip_range_vf is None:
                    values_pred = values
                else:
                    old_values = torch.stack([d.old_values for d in datas])
                    values_pred = old_values + torch.clamp(values - old_values, -clip_range_vf, clip_range_vf)
                value_loss = ((torch.stack([d.returns for d in datas]) - values_pred) ** 2).mean(dim=1)  # F.mse_loss per seed
                entropy_loss = -torch.mean(-log_prob, dim=1) if entropy is None else -torch.mean(entropy, dim=1)
                loss = policy_loss + first.ent_coef * entropy_loss + first.vf_coef * value_loss
                with torch.no_grad():
                    log_ratio = log_prob - old_log_prob
                    approx_kl = torch.mean((torch.exp(log_ratio) - 1) - log_ratio, dim=1)
                took_part = list(active)
                rows.append((took_part, epoch, torch.stack([
                    policy_loss.detach(), clip_fraction, value_loss.detach(), entropy_loss.detach(), approx_kl, loss.detach(),
                ])))
                stepping = list(active)
                if first.target_kl is not None:
                    for i, kl in enumerate(approx_kl.tolist()):
                        if active[i] and kl > 1.5 * models[i].target_kl:
                            stepping[i] = False
                            if models[i].verbose >= 1:
                                print(f"Early stopping at step {epoch} due to reaching max kl: {kl:.2f}")
                stacked.zero_grad()
                if all(stepping):
                    loss.sum().backward()
                else:
                    (loss * torch.tensor(stepping, dtype=loss.dtype)).sum().backward()
                for i, seed in enumerate(seeds):
                    if seed.on_gradients is not None and stepping[i]:
                        seed.on_gradients([None if p.grad is None else p.grad[i] for p in stacked.params])
                stacked.clip_grad_norm(first.max_grad_norm)
                stacked.adam_step(lrs, stepping)
                active = stepping
                if not any(active):
                    break
            for i, model in enumerate(models):  # SB3 counts the epoch an early stop broke off
                if any(r[0][i] and r[1] == epoch for r in rows):
                    model._n_updates += 1
            if not any(active):
                break
        stacked.write_back()
        table = torch.stack([r[2] for r in rows]).double()  # (minibatches, 6, K)
        for i, model in enumerate(models):
            mine = [j for j, r in enumerate(rows) if r[0][i]]
            last_epoch = rows[mine[-1]][1]
            kl_rows = [j for j in mine if rows[j][1] == last_epoch]
            means = table[mine, :4, i].mean(dim=0).tolist()
            explained_var = explained_variance(model.rollout_buffer.values.flatten(), model.rollout_buffer.returns.flatten())
            logger = model.logger
            logger.record("train/entropy_loss", means[3])
            logger.record("train/policy_gradient_loss", means[0])
            logger.record("train/value_loss", means[2])
            logger.record("train/approx_kl", float(table[kl_rows, 4, i].mean()))
            logger.record("train/clip_fraction", means[1])
            logger.record("train/loss", float(table[mine[-1], 5, i]))
            logger.record("train/explained_variance", explained_var)
            if hasattr(model.policy, "log_std"):
                logger.record("train/std", torch.exp(model.policy.log_std).mean().item())
            logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
            logger.record("train/clip_range", clip_ranges[i])
            if clip_ranges_vf is not None:
                logger.record("train/clip_range_vf", clip_ranges_vf[i])


def _peeked(generator: Iterator[Any]) -> Iterator[Any]:
    """The generator with its first item drawn now (SB3's buffer draws its permutation there)."""
    first = next(generator)

    def chain() -> Iterator[Any]:
        yield first
        yield from generator

    return chain()


def _stack_obs(observations: list[Any]) -> Any:
    if isinstance(observations[0], dict):
        return {key: torch.stack([o[key] for o in observations]) for key in observations[0]}
    return torch.stack(observations)
