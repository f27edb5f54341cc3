"""python docs/probes/encoder_in_loop.py MODEL OUT.json SHARD N: one-shot imitation with the encoder fed the reference relative to
the simulated body at every step (the rows' features), against the clip's frames on themselves."""
import json, sys
import numpy as np, torch
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.features import split_observation
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY
from npmp_studio.model.imitation import make_env, encode_reference, imitate, expert_returns
from npmp_studio.model.train import load_model
torch.set_num_threads(1)
model, _, meta = load_model(sys.argv[1])
lib = ClipLibrary(DEFAULT_REFERENCES); returns = expert_returns(DEFAULT_EXPERTS_SUMMARY)
names = sorted(meta['clips'])[int(sys.argv[3])::int(sys.argv[4])]
@torch.no_grad()
def closed(env):
    env.reset(0); n = env.last_step; z = torch.zeros(1, model.config.latent_size); rewards = []; survived = 0
    for t in range(n):
        proprio, ref = split_observation(env)
        z, _ = model.encode_step(torch.from_numpy(ref)[None].float(), z)
        a = model.decode(torch.from_numpy(proprio)[None], z)[0].numpy()
        r = env.step(a); rewards.append(r.reward)
        if r.failed: break
        survived = t + 1
    return survived / n, float(np.sum(rewards[:survived])) / n
res = []
for name in names:
    env = make_env(lib.load(name)); er = returns.get(name)
    run = imitate(model, env, encode_reference(model, env))
    ol = (run.normalized_length, float(np.sum(run.rewards[:run.survived_steps])) / run.clip_steps / er)
    cl_len, cl_ret = closed(env)
    rec = {'clip': name, 'open': [round(ol[0], 4), round(ol[1], 4)], 'closed': [round(cl_len, 4), round(cl_ret / er, 4)]}
    res.append(rec); print(json.dumps(rec), flush=True)
json.dump(res, open(sys.argv[2], 'w'))
