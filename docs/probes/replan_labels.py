"""python docs/probes/replan_labels.py MODEL TAKEOVER.json OUT_DIR SHARD NSHARDS: the re-planning expert's labels along
the decoder's own one-shot runs, where the time-indexed law no longer saves them.

For each clip whose run falls and whose expert's law saves it from some earlier step (`takeover.py`'s output), the
decoder's one-shot run is replayed (deterministic: no noise) and every state from the law's last saving handover (at
least 35 steps before the fall, so that a training window of 30 fits) to the fall is labelled twice: by the clip's
receding-horizon iLQR solved from that state (warm-started from its previous solve, the plan shifted) and by the law.
Writes OUT_DIR/<clip>.npz with the rows in the DAgger layout (`npmp_studio.model.dagger`) and both labels
(with --law-only the same rows, both labels the law's: the control)."""
import json, sys, time
from pathlib import Path
import numpy as np, torch
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.features import physics_state
from npmp_studio.datasets.features import split_observation
from npmp_studio.datasets.stage import _resolve_expert, shipped_records
from npmp_studio.experts.ilqr import ILQRConfig, Tracker
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERT_NOMINALS, DEFAULT_REFERENCES_WORK
from npmp_studio.humanoid import load_humanoid
from npmp_studio.model.imitation import encode_features, make_env, reference_on_itself
from npmp_studio.model.train import load_model
from npmp_studio.references.dynamics import accelerations
from npmp_studio.references.feedforward import activations
torch.set_num_threads(1)
model_path, takeover_path, out_dir, shard, nshards = sys.argv[1], sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
out_dir.mkdir(parents=True, exist_ok=True)
LAW_ONLY = '--law-only' in sys.argv[6:]  # the same rows, labelled by the law alone (the control; seconds)
MIN_ROWS = 35
model, _, _ = load_model(model_path)
lib = ClipLibrary(DEFAULT_REFERENCES)
records = shipped_records(DEFAULT_EXPERTS_SUMMARY)
body = load_humanoid()
for r in [r for r in json.load(open(takeover_path)) if 'last_saving_handover' in r][shard::nshards]:
    name = r['clip']
    if (out_dir / f'{name}.npz').is_file():
        continue
    expert, _ = _resolve_expert(Path(DEFAULT_REFERENCES_WORK.parent / 'experts'), DEFAULT_EXPERT_NOMINALS, name, records.get(name))
    reference, extras = lib.load(name), lib.extras(name)
    record = records.get(name, {})
    config = ILQRConfig(**(record.get('mpc_settings') or (record.get('nominal') or {}).get('mpc') or {}))
    ctrl, act0 = extras['ctrl'].astype(float), extras['act0'].astype(float)
    qvel, _ = accelerations(body, reference.qpos, reference.dt_s)
    tracker = Tracker(body, reference.qpos, qvel, ctrl, activations(body, ctrl, act0), config)
    env = make_env(reference)
    features = reference_on_itself(env)
    latents = torch.from_numpy(encode_features(model, features))
    first = max(0, min(r['last_saving_handover'], r['fall'] - MIN_ROWS))
    rows = {k: [] for k in ('proprio', 'reference', 'state', 'time_step', 'mean_action', 'law_action', 'action', 'reward')}
    env.reset(0)
    plan, start, fell = None, time.perf_counter(), False
    for t in range(env.last_step):
        proprio, _ = split_observation(env)
        with torch.no_grad():
            action = model.decode(torch.from_numpy(proprio)[None], latents[t:t + 1])[0].numpy()
        if t >= first:
            state = np.concatenate([env.data.qpos, env.data.qvel, env.data.act])
            if plan is None:
                plan = expert.policy.controls[t:t + config.horizon].copy()
            else:  # the previous solve's plan, a step on
                plan = np.vstack([plan[1:], ctrl[min(t + len(plan) - 1, len(ctrl) - 1)][None]])
            if not LAW_ONLY:
                plan, _, _ = tracker.optimise(state, plan, t)
            else:
                plan = expert.policy.action(env.model, env.data, t)[None]
            rows['proprio'].append(proprio); rows['reference'].append(features[t]); rows['state'].append(physics_state(env))
            rows['time_step'].append(t); rows['mean_action'].append(plan[0].copy())
            rows['law_action'].append(expert.policy.action(env.model, env.data, t)); rows['action'].append(action)
        result = env.step(action)
        if t >= first:
            rows['reward'].append(result.reward)
        if result.failed:
            fell = True
            break
    arrays = {k: np.asarray(v, np.float32) for k, v in rows.items()}
    arrays['time_step'] = arrays['time_step'].astype(np.int32)
    np.savez(out_dir / f'{name}.npz', **arrays, fell_at=t, expected_fall=r['fall'])
    print(json.dumps({'clip': name, 'rows': len(arrays['proprio']), 'first': first, 'fell_at': t, 'expected_fall': r['fall'],
                      's_per_label': round((time.perf_counter() - start) / max(len(arrays['proprio']), 1), 2),
                      'mean_abs_label_difference': round(float(np.abs(arrays['mean_action'] - arrays['law_action']).mean()), 4)}), flush=True)
