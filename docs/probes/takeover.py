"""python docs/probes/takeover.py MODEL OUT.json SHARD NSHARDS: for the model's training clips, the model's one-shot run;
the expert's law (no noise) takes over k steps before the run's termination: does it recover? And, by bisection, the
last step of the run at which the law still saves the body (keeps it up to 40 steps past the decoder's fall, or the
clip's end): how long before the termination the run was already past its expert's reach."""
import json, sys
import numpy as np, torch
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.stage import _resolve_expert, shipped_records
from npmp_studio.datasets.features import split_observation
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERT_NOMINALS, DEFAULT_REFERENCES_WORK
from npmp_studio.model.imitation import make_env, encode_reference
from npmp_studio.model.train import load_model
from pathlib import Path
torch.set_num_threads(1)
model_path, out, shard, nshards = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
model, _, meta = load_model(model_path)
lib = ClipLibrary(DEFAULT_REFERENCES)
records = shipped_records(DEFAULT_EXPERTS_SUMMARY)
clips = sorted(meta['clips'])[shard::nshards]
KS = [0, 3, 5, 10, 15, 20, 30]
SAVED_PAST = 40  # steps past the decoder's fall the law must hold the body to count as saving it

@torch.no_grad()
def run(env, z, expert, switch, until=None):
    """decoder until step `switch`, then the expert's law; returns the last step survived (at most `until`)"""
    env.reset(0)
    last = env.last_step
    steps = min(len(z), last, until or last)
    for t in range(steps):
        if t < switch:
            proprio, _ = split_observation(env)
            a = model.decode(torch.from_numpy(proprio)[None], z[t:t+1])[0].numpy()
        else:
            a = expert.policy.action(env.model, env.data, t)
        if env.step(a).failed:
            return t
    return steps

res = []
for name in clips:
    expert, _ = _resolve_expert(Path(DEFAULT_REFERENCES_WORK.parent / 'experts'), DEFAULT_EXPERT_NOMINALS, name, records.get(name))
    env = make_env(lib.load(name))
    z = torch.from_numpy(encode_reference(model, env).astype(np.float32))
    n = min(len(z), env.last_step)
    fall = run(env, z, expert, n + 1)
    r = {'clip': name, 'steps': n, 'fall': fall, 'expert_from_start': run(env, z, expert, 0)}
    if fall < n:
        r['takeover'] = {k: run(env, z, expert, max(fall - k, 0)) for k in KS}
        until = min(fall + SAVED_PAST, n)
        if run(env, z, expert, 0, until) >= until:
            saves, falls = 0, fall  # the law from step `saves` keeps the body up to `until`; from `falls` it does not
            while falls - saves > 2:
                mid = (saves + falls) // 2
                saves, falls = (mid, falls) if run(env, z, expert, mid, until) >= until else (saves, mid)
            r['last_saving_handover'] = saves
            r['past_reach_for'] = fall - saves
    res.append(r); print(json.dumps(r), flush=True)
json.dump(res, open(out, 'w'))
