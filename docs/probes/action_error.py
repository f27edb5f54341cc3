"""python docs/probes/action_error.py MODEL OUT.json SHARD N: along the one-shot run, RMS(decoder action - expert label) per step, by
steps before the termination; and along the expert's own run (no noise) for comparison."""
import json, sys
import numpy as np, torch
from pathlib import Path
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.stage import _resolve_expert, shipped_records
from npmp_studio.datasets.features import split_observation
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERT_NOMINALS, DEFAULT_REFERENCES_WORK
from npmp_studio.model.imitation import make_env, encode_reference
from npmp_studio.model.train import load_model
torch.set_num_threads(1)
model, _, meta = load_model(sys.argv[1])
lib = ClipLibrary(DEFAULT_REFERENCES); records = shipped_records(DEFAULT_EXPERTS_SUMMARY)
clips = sorted(meta['clips'])[int(sys.argv[3])::int(sys.argv[4])]
@torch.no_grad()
def run(env, z, expert, drive):
    env.reset(0); n = min(len(z), env.last_step); err = []
    for t in range(n):
        proprio, _ = split_observation(env)
        a = model.decode(torch.from_numpy(proprio)[None], z[t:t+1])[0].numpy()
        e = expert.policy.action(env.model, env.data, t)
        err.append(float(np.sqrt(np.mean((a - np.clip(e, -1, 1)) ** 2))))
        if env.step(a if drive == 'decoder' else e).failed:
            return t, err
    return n, err
res = []
for name in clips:
    expert, _ = _resolve_expert(Path(DEFAULT_REFERENCES_WORK.parent / 'experts'), DEFAULT_EXPERT_NOMINALS, name, records.get(name))
    env = make_env(lib.load(name))
    z = torch.from_numpy(encode_reference(model, env).astype(np.float32))
    fall, err = run(env, z, expert, 'decoder')
    efall, eerr = run(env, z, expert, 'expert')
    res.append({'clip': name, 'steps': min(len(z), env.last_step), 'fall': fall, 'err': err, 'expert_fall': efall, 'err_on_expert_run': eerr})
    print(name, fall, np.round(np.mean(err[:20]),3), np.round(np.mean(eerr),3), flush=True)
json.dump(res, open(sys.argv[2], 'w'))
