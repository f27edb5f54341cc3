"""python docs/probes/snap_drift.py MODEL TAKEOVER.json OUT.json: at k steps before the one-shot run's termination, the body's
planar drift (root xy) and heading (yaw) put back on the reference's, then the expert's law or the decoder runs on."""
import json, sys
import numpy as np, torch, mujoco
from pathlib import Path
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.stage import _resolve_expert, shipped_records
from npmp_studio.datasets.features import split_observation
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERT_NOMINALS, DEFAULT_REFERENCES_WORK
from npmp_studio.model.imitation import make_env, encode_reference
from npmp_studio.model.train import load_model
torch.set_num_threads(1)
model, _, _ = load_model(sys.argv[1])
lib = ClipLibrary(DEFAULT_REFERENCES); records = shipped_records(DEFAULT_EXPERTS_SUMMARY)
probe = [r for r in json.load(open(sys.argv[2])) if 'takeover' in r]

def yaw(q):
    w, x, y, z = q
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

def snap(env, s, mode):
    d = env.data; ref = env.reference.qpos(s)
    qpos, qvel = d.qpos.copy(), d.qvel.copy()
    if 'yaw' in mode:
        dy = yaw(ref[3:7]) - yaw(qpos[3:7])
        rz = np.array([np.cos(dy / 2), 0, 0, np.sin(dy / 2)]); out = np.zeros(4)
        mujoco.mju_mulQuat(out, rz, qpos[3:7]); qpos[3:7] = out
        c, s_ = np.cos(dy), np.sin(dy)
        qvel[0:2] = [c * qvel[0] - s_ * qvel[1], s_ * qvel[0] + c * qvel[1]]
    if 'xy' in mode:
        qpos[0:2] = ref[0:2]
    env.place(qpos, qvel, d.act.copy(), s, d.ctrl.copy())

@torch.no_grad()
def run(env, z, expert, switch, mode, then):
    env.reset(0); n = min(len(z), env.last_step); info = None
    for t in range(n):
        if t == switch:
            ref = env.reference.qpos(t)
            info = (float(np.linalg.norm(env.data.qpos[0:2] - ref[0:2])), float(np.degrees(abs((yaw(env.data.qpos[3:7]) - yaw(ref[3:7]) + np.pi) % (2 * np.pi) - np.pi))))
            if mode: snap(env, t, mode)
        if t < switch or then == 'decoder':
            proprio, _ = split_observation(env)
            a = model.decode(torch.from_numpy(proprio)[None], z[t:t+1])[0].numpy()
        else:
            a = expert.policy.action(env.model, env.data, t)
        if env.step(a).failed:
            return t, info
    return n, info

res = []
for r in probe:
    name = r['clip']
    expert, _ = _resolve_expert(Path(DEFAULT_REFERENCES_WORK.parent / 'experts'), DEFAULT_EXPERT_NOMINALS, name, records.get(name))
    env = make_env(lib.load(name))
    z = torch.from_numpy(encode_reference(model, env).astype(np.float32))
    out = {'clip': name, 'steps': r['steps'], 'fall': r['fall']}
    for k in (10, 20, 30):
        s = max(r['fall'] - k, 0)
        for mode in ('xy', 'xy_yaw'):
            for then in ('expert', 'decoder'):
                end, info = run(env, z, expert, s, mode, then)
                out[f'{k}_{mode}_{then}'] = end
        out[f'{k}_drift_m_yaw_deg'] = info
    res.append(out); print(json.dumps(out), flush=True)
json.dump(res, open(sys.argv[3], 'w'))
