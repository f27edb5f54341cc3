"""python docs/probes/replan_takeover.py MODEL TAKEOVER.json OUT.json SHARD NSHARDS: does a re-planning expert save the
decoder's one-shot runs where the time-indexed law no longer does?

TAKEOVER.json is `takeover.py`'s output for the same model: per clip that fell, the last step at which the expert's
law (noise-free) still saves the body. Here the decoder runs `PAST` steps beyond that step, where the law no longer
saves it, and the clip's own receding-horizon iLQR (the MPC settings its nominal was made with where its record names them, else the default's; warm-started from the
nominal's controls) takes over from the decoder's physics state; it saves the run if the body stays up to 40 steps
past the decoder's fall (or the clip's end), takeover.py's criterion. Where it saves, it is tried again halfway
between that step and the decoder's fall. The law's run from the same handover is recorded beside it as the control.
Costs seconds per control step (the MPC's derivatives by finite differences); with --fixed-jacobians the solves
use the expert nominal's control-step Jacobians instead (the true dynamics in the rollouts), a fraction of a second;
with --refresh-jacobians N each solve linearises only its first N steps afresh and reuses the previous solve's
Jacobians for the rest (`Tracker`'s jacobian_refresh_steps)."""
import json, sys, time
import mujoco
import numpy as np, torch
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.stage import _resolve_expert, shipped_records
from npmp_studio.datasets.features import split_observation
from npmp_studio.experts.feedback import linearise, sanitise_jacobians
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.humanoid import load_humanoid
from npmp_studio.experts.mpc import run_expert
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERT_NOMINALS, DEFAULT_REFERENCES_WORK
from npmp_studio.model.imitation import make_env, encode_reference
from npmp_studio.model.train import load_model
from pathlib import Path
torch.set_num_threads(1)
model_path, takeover_path, out, shard, nshards = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
FIXED_JACOBIANS = '--fixed-jacobians' in sys.argv[6:]  # the solves linearise along the expert's nominal, not online
REFRESH = int(sys.argv[sys.argv.index('--refresh-jacobians') + 1]) if '--refresh-jacobians' in sys.argv else None
PAST = 10  # steps (0.3 s) past the law's last saving handover
SAVED_PAST = 40
model, _, meta = load_model(model_path)
lib = ClipLibrary(DEFAULT_REFERENCES)
records = shipped_records(DEFAULT_EXPERTS_SUMMARY)
takeover = [r for r in json.load(open(takeover_path)) if 'last_saving_handover' in r][shard::nshards]


@torch.no_grad()
def decoder_state(env, z, steps):
    """the physics state (qpos, qvel, act) after the decoder's first `steps` steps"""
    env.reset(0)
    for t in range(steps):
        proprio, _ = split_observation(env)
        if env.step(model.decode(torch.from_numpy(proprio)[None], z[t:t+1])[0].numpy()).failed:
            raise RuntimeError(f'decoder fell at {t} before the handover {steps}')
    return np.concatenate([env.data.qpos, env.data.qvel, env.data.act])


def law_from(env, expert, state, start, until):
    env.reset(start)
    nq, nv = env.model.nq, env.model.nv
    env.data.qpos[:], env.data.qvel[:], env.data.act[:] = state[:nq], state[nq:nq + nv], state[nq + nv:]
    mujoco.mj_forward(env.model, env.data)
    for t in range(start, until):
        if env.step(expert.policy.action(env.model, env.data, t)).failed:
            return t
    return until


res = []
for r in takeover:
    name = r['clip']
    expert, _ = _resolve_expert(Path(DEFAULT_REFERENCES_WORK.parent / 'experts'), DEFAULT_EXPERT_NOMINALS, name, records.get(name))
    reference = lib.load(name)
    extras = lib.extras(name)
    record = records.get(name, {})
    settings = record.get('mpc_settings') or (record.get('nominal') or {}).get('mpc') or {}  # else the default MPC's
    mpc = ILQRConfig(**settings)
    jacobians = None
    if FIXED_JACOBIANS:
        a, b, _ = sanitise_jacobians(*linearise(load_humanoid(), expert.policy.states, expert.policy.controls))
        jacobians = (a, b)
    env = make_env(reference)
    z = torch.from_numpy(encode_reference(model, env).astype(np.float32))
    until = min(r['fall'] + SAVED_PAST, r['steps'])
    out_r = {'clip': name, 'fall': r['fall'], 'last_saving_handover': r['last_saving_handover'], 'until': until, 'mpc_settings': settings, 'tries': []}
    handovers = [r['last_saving_handover'] + PAST]
    while handovers:
        h = handovers.pop()
        if h >= r['fall']:
            break
        state = decoder_state(env, z, h)
        law = law_from(env, expert, state, h, until)
        start = time.perf_counter()
        run = run_expert(reference, extras['ctrl'].astype(float), extras['act0'].astype(float), mpc, max_steps=until,
                         first_step=h, first_state=state, first_plan=expert.policy.controls[h:h + mpc.horizon], nominal_jacobians=jacobians,
                         jacobian_refresh_steps=REFRESH)
        saved = run.survived_steps >= until
        out_r['tries'].append({'handover': h, 'law_survived_to': law, 'mpc_survived_to': run.survived_steps, 'mpc_saves': saved,
                               'mpc_s_per_step': round((time.perf_counter() - start) / max(len(run.controls), 1), 2)})
        print(json.dumps(out_r['tries'][-1] | {'clip': name}), flush=True)
        mid = (h + r['fall']) // 2
        if saved and mid > h + 2:
            handovers.append(mid)
    res.append(out_r)
    json.dump(res, open(out, 'w'))
