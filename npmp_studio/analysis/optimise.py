"""Latent optimisation (paper eq. 10): fit z_1..z_T so that the decoder reproduces the expert's
actions along the expert's states, starting from the encoder's latents; then run in physics.

Loss: ``sum_t ||mu(s_t, z_t) - a*_t||^2 + prior_weight * sum_t -log p(z_t | z_{t-1})``. The
prior term keeps the latents where the decoder was trained (an unregularised fit can wander to
latents whose closed-loop behaviour is poor although their actions match on the nominal
states). Its weight, 1e-3, was chosen by scale: a step's action error is ~56 x 0.05^2 = 0.14 and
its prior term ~latent/2 = 30 at stationarity, so 1e-3 makes it a tenth of the fit.

Relabelling (``relabel_rounds``, DAgger in latent space): a fit on the nominal's states alone
lowers the action error ten-fold but barely the falls, because in physics the decoder leaves
the nominal and meets states it was never fitted on. With an expert, each round runs the
decoder with the current latents in physics, labels every state it visited with what the
expert's feedback law ``mu_E(s, t) = a*_t - K_t (s - s*_t)`` would do there, and refits the
latents on all labels so far (each label tied to its step's latent). As in DAgger, the run
that collects the labels mixes the expert into the decoder (``relabel_mix``, beta: first the
expert's own law, then less each round), so the labels cover the whole clip from the first
round instead of ending where the decoder falls. Every round is run in physics with the
decoder alone anyway, so the clip keeps the latents that did best there, the one-shot's
included.

Search in physics (``search_rounds``): the action fit stands in for the return in physics; a
last, cheap stage perturbs the best latents found (smooth noise shaped like the prior, from a
little before where the run falls) and keeps a perturbation whenever it scores higher in
physics, the score the clip is judged by.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.features import split_observation
from npmp_studio.model.imitation import ImitationRun, encode_reference, imitate, make_env
from npmp_studio.model.networks import NPMP


@dataclass(frozen=True)
class OptimiseConfig:
    iterations: int = 60
    learning_rate: float = 0.1
    """60 Adam steps at 0.1 reach the action error of 150 at 0.05 (cmu_007_05: 1.09 -> 0.117 vs 0.113)."""
    prior_weight: float = 1e-3
    relabel_rounds: int = 10
    """Rounds of relabelling by the expert's feedback law after the fit (0: eq. 10 alone);
    clips without an expert skip them. With the expert mixed into the labelling runs (below),
    the best run is found by round 5-9 on most clips (docs/RESULTS.md)."""
    relabel_iterations: int = 150
    """Adam steps per round (the labels grow each round; 60 underfit them)."""
    relabel_mix: float = 1.0
    """DAgger's beta: the share of the expert's action in the action run while labelling, in
    the first round (0: the decoder alone, as it will run). Without it the labels end where the
    decoder falls, and each round gets only a few steps further: on 8 failed clips the median
    relative return was 0.42 with 0 and 0.64 with 0.5 (decay 0.7) after 8 rounds, 0.75 with 1.0
    (decay 0.75) after 10 (docs/RESULTS.md)."""
    relabel_mix_decay: float = 0.75
    """The mix is multiplied by this each round."""
    relabel_noise: float = 0.0
    """Std of i.i.d. action noise while labelling (DART: labels beside the decoder's path too).
    Off: 0.05 with 2 runs a round was below no noise on 5 of 5 clips measured."""
    relabel_rollouts: int = 1
    """Labelling rollouts per round (more than one only helps with noise)."""
    search_rounds: int = 30
    """Rounds of a search in physics after the fit and the relabelling: each round runs
    ``search_samples`` perturbations of the best latents so far (smooth AR(1) noise, from
    ``search_window`` steps before where the best run falls, or over the whole clip once it
    runs to the end) and keeps the best if it scores higher. It optimises the physics return
    itself, which the action fit only stands in for. Cheap: a run is ~1 ms a control step, so
    30 rounds of 9 are ~35 s on a 4 s clip that runs to the end (0 turns it off)."""
    search_samples: int = 9
    search_sigmas: tuple[float, ...] = (0.1, 0.3, 1.0)
    """The noise's std, in units of the prior's, sample ``k`` of a round taking ``k % 3``: on
    6 clips after 10 rounds a single std did best at 0.3 on 4, 1.0 on one, 0.1 on one."""
    search_window: int = 30
    wide_search_rounds: int = 30
    """Rounds of a second search after the first, only while the best run still falls: the
    same (1 + n) strategy with the perturbation starting further back before the fall (sample
    ``k`` from ``wide_search_windows[(k // 3) % 3]`` steps before it), for falls whose cause lies
    earlier than ``search_window`` steps before them. It runs after the first search and keeps
    its best, so a run with it is never below the same run without it (0: off). After the
    default rounds and search, 30 of them raised 4 of 6 falling clips by 0.01-0.08 for ~10 s
    a clip (docs/RESULTS.md); clips whose best run reaches the end skip it."""
    wide_search_windows: tuple[int, ...] = (90, 180, 360)
    relabel_tuned_law: bool = False
    """Label with the expert's per-clip tuned LQR weights (``experts.tuning``) instead of the
    default weights. Off: on the 9 failed clips measured, 20 rounds with the tuned laws (stiffer
    on all 9) scored below the default law's on 7 (mean relative return -0.04, docs/RESULTS.md),
    although the tuned laws fall less under noise. The shipped decoder was trained on the
    default laws' rollouts, so the default law's labels are the behaviour it already knows."""
    label_batch: int = 0
    """Rows per Adam step, drawn at random (0: all rows; their number grows every round). 256
    made the rounds 2-3x faster but scored lower on 3 of 4 clips (cmu_005_01 0.89 -> 0.64)."""

    def __post_init__(self) -> None:
        minimum = {"iterations": 1, "relabel_rounds": 0, "relabel_iterations": 1, "relabel_rollouts": 1,
                   "search_rounds": 0, "search_samples": 1, "wide_search_rounds": 0, "label_batch": 0}
        for name, low in minimum.items():
            if getattr(self, name) < low:
                raise ValueError(f"OptimiseConfig: {name} must be >= {low}, got {getattr(self, name)}")
        if not 0.0 <= self.relabel_mix <= 1.0:
            raise ValueError(f"OptimiseConfig: relabel_mix must be in [0, 1], got {self.relabel_mix}")
        if self.learning_rate <= 0 or self.prior_weight < 0 or self.relabel_noise < 0:
            raise ValueError("OptimiseConfig: learning_rate must be > 0, prior_weight and relabel_noise >= 0")


class OptimisationCancelled(Exception):
    """``should_stop`` said stop: the latents were left unfinished and not run in physics."""


StopCheck = Callable[[], bool]
"""Asked between Adam steps; True stops the optimisation (a user's Cancel)."""
Progress = Callable[[int, int], None]
"""Told ``(steps done, steps in all)`` after each Adam step."""


@dataclass
class Demonstration:
    """States (proprioception) and actions to fit: the expert's nominal, or the reference's."""

    proprio: np.ndarray
    actions: np.ndarray
    source: str
    steps: np.ndarray | None = None
    """Latent index of each row (None: row ``t`` is step ``t``); relabelled rows repeat steps."""

    def step_index(self) -> np.ndarray:
        return np.arange(len(self.actions)) if self.steps is None else self.steps

    def extended(self, proprio: np.ndarray, actions: np.ndarray, steps: np.ndarray) -> "Demonstration":
        """These rows and the given ones (labels aggregated over relabelling rounds)."""
        return Demonstration(np.concatenate([self.proprio, proprio]), np.concatenate([self.actions, actions]),
                             self.source, np.concatenate([self.step_index(), steps]))


def expert_demonstration(reference: ReferenceTrajectory, nominal_path: str | Path) -> Demonstration:
    """The shipped expert nominal (``assets/experts/<clip>.npz``) observed as the decoder sees it."""
    with np.load(nominal_path) as nominal:
        states, controls = nominal["states"].astype(float), nominal["controls"].astype(float)
    env = make_env(reference)
    env.reset(0)
    nq, nv = env.model.nq, env.model.nv
    steps = min(len(controls), env.last_step)
    proprio = []
    for t in range(steps):
        last = controls[t - 1] if t else np.zeros(env.model.nu)
        env.place(states[t, :nq], states[t, nq : nq + nv], states[t, nq + nv :], t, last)
        proprio.append(split_observation(env)[0])
    return Demonstration(np.asarray(proprio), controls[:steps].astype(np.float32), "expert")


def reference_demonstration(reference: ReferenceTrajectory) -> Demonstration:
    """Without an expert: the reference's own states, and as actions the position targets that
    hold each next frame (what a perfect tracker of a slow motion would command)."""
    env = make_env(reference)
    env.reset(0)
    proprio, actions = [], []
    for t in range(env.last_step):
        hold = env.hold_action(env.reference.joints[t])
        env.place(env.reference.qpos(t), env.reference.qvel(t), hold, t, hold)
        proprio.append(split_observation(env)[0])
        actions.append(env.hold_action(env.reference.joints[t + 1]))
    return Demonstration(np.asarray(proprio), np.asarray(actions, np.float32), "reference")


def optimise_latents(model: NPMP, demo: Demonstration, initial: np.ndarray, config: OptimiseConfig = OptimiseConfig(),
                     *, should_stop: StopCheck | None = None, progress: Progress | None = None):
    """Optimised latents (T, L) and the per-step action error before and after.

    ``should_stop`` is asked before each Adam step (OptimisationCancelled when it says True);
    ``progress`` is told the steps done after each."""
    index = demo.step_index()
    if demo.steps is None:
        steps = min(len(initial), len(demo.actions))
        rows = np.arange(steps)
    else:
        steps = len(initial)
        rows = np.flatnonzero(index < steps)
    proprio = torch.from_numpy(demo.proprio[rows].astype(np.float32))
    target = torch.from_numpy(demo.actions[rows].astype(np.float32))
    row_step = torch.from_numpy(index[rows].astype(np.int64))
    z = torch.tensor(initial[:steps], dtype=torch.float32, requires_grad=True)
    alpha, prior_var = model.config.alpha, 1.0 - model.config.alpha**2
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    optimiser = torch.optim.Adam([z], lr=config.learning_rate)
    generator = torch.Generator().manual_seed(0)

    def action_error(batch: torch.Tensor | None = None) -> torch.Tensor:
        if batch is None:
            return ((model.decode(proprio, z[row_step]) - target) ** 2).sum(-1)
        return ((model.decode(proprio[batch], z[row_step[batch]]) - target[batch]) ** 2).sum(-1)

    with torch.no_grad():
        before = action_error().mean().item()
    try:
        for iteration in range(config.iterations):
            if should_stop is not None and should_stop():
                raise OptimisationCancelled(f"cancelled after {iteration} of {config.iterations} steps")
            optimiser.zero_grad()
            prior = (z[0] ** 2).sum() / 2 + ((z[1:] - alpha * z[:-1]) ** 2).sum() / (2 * prior_var)
            if 0 < config.label_batch < len(rows):  # the mean over a random batch, scaled to the sum
                batch = torch.randint(len(rows), (config.label_batch,), generator=generator)
                fit = action_error(batch).mean() * len(rows)
            else:
                fit = action_error().sum()
            loss = fit + config.prior_weight * prior
            loss.backward()
            optimiser.step()
            if progress is not None:
                progress(iteration + 1, config.iterations)
        with torch.no_grad():
            after = action_error().mean().item()
    finally:  # a cancel must leave the shared model trainable as it found it
        for parameter in model.parameters():
            parameter.requires_grad_(True)
    return z.detach().numpy(), before, after


def run_summary(run: ImitationRun, expert_return: float | None) -> dict:
    per_step = float(np.sum(run.rewards[: run.survived_steps])) / max(run.clip_steps, 1)
    return {
        "normalized_length": round(run.normalized_length, 4),
        "normalized_return": round(run.normalized_return, 4),
        "relative_return": None if expert_return is None else round(per_step / expert_return, 4),
    }


def relabelled_rows(model: NPMP, env, latents: np.ndarray, policy, *, mix: float = 0.0, noise: float = 0.0,
                    rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the decoder with ``latents`` in physics; every state it visits (until it falls),
    observed as the decoder sees it, with the expert ``policy``'s action there and the step.
    ``mix``: the action run is ``mix`` x the expert's + (1 - mix) x the decoder's; ``noise``: plus
    Gaussian noise of that std (``rng``)."""
    env.reset(0)
    steps = min(len(latents), env.last_step, len(policy.controls))
    z = torch.from_numpy(np.asarray(latents, dtype=np.float32))
    proprio, actions = [], []
    with torch.no_grad():
        for t in range(steps):
            observed, _ = split_observation(env)
            proprio.append(observed)
            label = policy.action(env.model, env.data, t)
            actions.append(label)
            action = model.decode(torch.from_numpy(observed)[None], z[t : t + 1])[0].numpy()
            if mix:
                action = mix * label + (1.0 - mix) * action
            if noise:
                action = np.clip(action + noise * rng.standard_normal(action.shape), -1.0, 1.0)
            if env.step(action).failed:
                break
    return np.asarray(proprio), np.asarray(actions, np.float32), np.arange(len(actions))


def _physics_score(run: ImitationRun) -> float:
    """What the clip keeps the best of: the return over the clip's steps (falls end it)."""
    return float(np.sum(run.rewards[: run.survived_steps]))


def optimise_clip(model: NPMP, library_path: str | Path, clip: str, nominal_dir: str | Path | None,
                  expert_return: float | None, config: OptimiseConfig = OptimiseConfig(), *,
                  should_stop: StopCheck | None = None, progress: Progress | None = None,
                  experts_work_dir: str | Path | None = None) -> dict:
    """One-shot latents, optimised latents, both run in physics: the CLI's record and the latents.
    ``should_stop`` and ``progress``: see :func:`optimise_latents`. Relabelling takes the
    expert's gains from ``experts_work_dir`` (default ``runs/experts``) or fits them along the
    nominal (:func:`npmp_studio.analysis.expert_rollout.find_expert`)."""
    reference = ClipLibrary(library_path).load(clip)
    started = time.perf_counter()
    env = make_env(reference)
    initial = encode_reference(model, env)
    nominal = None if nominal_dir is None else Path(nominal_dir) / f"{clip}.npz"
    with_expert = nominal is not None and nominal.is_file()
    demo = expert_demonstration(reference, nominal) if with_expert else reference_demonstration(reference)
    rounds = config.relabel_rounds if with_expert else 0
    total = config.iterations + rounds * config.relabel_iterations + config.search_rounds + config.wide_search_rounds

    def progress_from(offset: int) -> Progress | None:
        return None if progress is None else (lambda done, _: progress(offset + done, total))

    latents, error_before, error_after = optimise_latents(model, demo, initial, config,
                                                          should_stop=should_stop, progress=progress_from(0))
    record: dict = {}
    nominal_demo = demo
    if rounds:
        from npmp_studio.analysis.expert_rollout import find_expert
        from npmp_studio.facade import DEFAULT_REFERENCES_WORK

        work = Path(experts_work_dir) if experts_work_dir is not None else DEFAULT_REFERENCES_WORK.parent / "experts"
        expert, gains_source = find_expert(clip, work_dir=work, nominal_dir=Path(nominal_dir), tuned=config.relabel_tuned_law)
        one_shot = imitate(model, env, initial)
        best_latents, best_score = initial, _physics_score(one_shot)
        scores = [round(best_score, 3)]
        round_config = dataclasses.replace(config, iterations=config.relabel_iterations)
        rng = np.random.default_rng(0)
        for done in range(rounds + 1):
            run = imitate(model, env, latents)
            scores.append(round(_physics_score(run), 3))
            if _physics_score(run) > best_score:
                best_latents, best_score = latents, _physics_score(run)
            if done == rounds:
                break
            mix = config.relabel_mix * config.relabel_mix_decay**done
            for _ in range(config.relabel_rollouts):
                demo = demo.extended(*relabelled_rows(model, env, latents, expert.policy, mix=mix,
                                                      noise=config.relabel_noise, rng=rng))
            latents, _, error_after = optimise_latents(model, demo, latents, round_config, should_stop=should_stop,
                                                       progress=progress_from(config.iterations + done * config.relabel_iterations))
        latents = best_latents
        error_after = action_error_of(model, nominal_demo, latents)
        record = {"relabel_rounds": rounds, "gains": gains_source,
                  "round_returns": scores, "kept": "one-shot" if latents is initial else "optimised"}
    if config.search_rounds:
        found, search_scores = search_in_physics(model, env, latents, config, should_stop=should_stop,
                                                 progress=progress_from(config.iterations + rounds * config.relabel_iterations))
        if found is not latents:
            latents, record["kept"] = found, "searched"
            error_after = action_error_of(model, nominal_demo, latents)
        record["search_returns"] = search_scores
    if config.wide_search_rounds and imitate(model, env, latents).survived_steps < min(len(latents), env.last_step):
        found, wide_scores = search_in_physics(model, env, latents, config, windows=config.wide_search_windows,
                                               rounds=config.wide_search_rounds, seed=1, should_stop=should_stop,
                                               progress=progress_from(config.iterations + rounds * config.relabel_iterations
                                                                      + config.search_rounds))
        if found is not latents:
            latents, record["kept"] = found, "searched"
            error_after = action_error_of(model, nominal_demo, latents)
        record["wide_search_returns"] = wide_scores
    elif config.wide_search_rounds and progress is not None:  # nothing to widen: the run reaches the end
        progress(total, total)
    seconds = time.perf_counter() - started
    before, after = imitate(model, env, initial), imitate(model, env, latents)
    return {
        "clip": clip,
        "demonstration": demo.source,
        "before": {**run_summary(before, expert_return), "action_error": round(error_before, 5)},
        "after": {**run_summary(after, expert_return), "action_error": round(error_after, 5)},
        "seconds": round(seconds, 2),
        **record,
        "latents": latents,
        "initial_latents": initial,
    }


@torch.no_grad()
def search_in_physics(model: NPMP, env, latents: np.ndarray, config: OptimiseConfig, *,
                      windows: tuple[int, ...] | None = None, rounds: int | None = None, seed: int = 0,
                      should_stop: StopCheck | None = None, progress: Progress | None = None) -> tuple[np.ndarray, list[float]]:
    """A (1 + n) evolution strategy on the physics score (:data:`OptimiseConfig.search_rounds`):
    the best latents found (``latents`` itself if nothing beat it) and the best score after
    each round. ``windows``: how many steps before the best run's fall the perturbation starts,
    sample ``k`` taking ``windows[(k // len(sigmas)) % len(windows)]`` (default: the config's
    ``search_window`` alone); ``rounds`` defaults to ``search_rounds``. Deterministic (``seed``)."""
    rng = np.random.default_rng(seed)
    windows = (config.search_window,) if windows is None else windows
    rounds = config.search_rounds if rounds is None else rounds
    sigmas = config.search_sigmas
    alpha = model.config.alpha
    best = np.asarray(latents, dtype=np.float32)
    run = imitate(model, env, best)
    best_score, best_end = _physics_score(run), run.survived_steps
    steps = min(len(best), env.last_step)
    scores, found_better = [round(best_score, 3)], False
    for done in range(rounds):
        improved = None
        for sample in range(config.search_samples):
            # Perturb from a little before where the best run falls: what comes before it already works.
            window = windows[(sample // len(sigmas)) % len(windows)]
            start = max(0, best_end - window) if best_end < steps else 0
            if should_stop is not None and should_stop():
                raise OptimisationCancelled("cancelled during the search in physics")
            noise = np.zeros_like(best)
            eps = rng.standard_normal((steps - start, best.shape[1])).astype(np.float32)
            for t in range(steps - start):  # AR(1) like the prior: smooth in time, unit variance
                noise[start + t] = eps[t] if t == 0 else alpha * noise[start + t - 1] + np.sqrt(1 - alpha**2) * eps[t]
            candidate = best + sigmas[sample % len(sigmas)] * noise
            trial = imitate(model, env, candidate)
            if _physics_score(trial) > (best_score if improved is None else improved[1]):
                improved = (candidate, _physics_score(trial), trial.survived_steps)
        if improved is not None:
            (best, best_score, best_end), found_better = improved, True
        scores.append(round(best_score, 3))
        if progress is not None:
            progress(done + 1, rounds)
    return (best if found_better else latents), scores


@torch.no_grad()
def action_error_of(model: NPMP, demo: Demonstration, latents: np.ndarray) -> float:
    """Mean per-step squared action error of ``latents`` on ``demo``'s own rows."""
    steps = min(len(latents), len(demo.actions))
    proprio = torch.from_numpy(demo.proprio[:steps].astype(np.float32))
    z = torch.from_numpy(np.asarray(latents[:steps], dtype=np.float32))
    return ((model.decode(proprio, z) - torch.from_numpy(demo.actions[:steps].astype(np.float32))) ** 2).sum(-1).mean().item()
