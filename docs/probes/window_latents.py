"""python docs/probes/window_latents.py MODEL OUT.json SHARD N W...: one-shot imitation with the latent of step t encoded from
z = 0 over the window [t-W+1, t] only (the training subsequences' length), against the usual whole-clip encoding."""
import json, sys
import numpy as np, torch
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY
from npmp_studio.model.imitation import make_env, reference_on_itself, encode_features, imitate, expert_returns
from npmp_studio.model.train import load_model
torch.set_num_threads(1)
model, _, _ = load_model(sys.argv[1])
lib = ClipLibrary(DEFAULT_REFERENCES); returns = expert_returns(DEFAULT_EXPERTS_SUMMARY)
names = sorted(lib.names())[int(sys.argv[3])::int(sys.argv[4])]
windows = [int(w) for w in sys.argv[5:]]

@torch.no_grad()
def windowed(features, W):
    ref = torch.from_numpy(np.asarray(features)); T = len(ref); L = model.config.latent_size
    out = []
    for t in range(T):
        z = torch.zeros(1, L)
        for u in range(max(0, t - W + 1), t + 1):
            z, _ = model.encode_step(ref[u:u+1], z)
        out.append(z[0])
    return torch.stack(out).numpy()

res = []
for name in names:
    ref = lib.load(name); env = make_env(ref)
    feats = reference_on_itself(env)
    rec = {'clip': name, 'split': ref.info.split}
    for W in [0] + windows:
        lat = encode_features(model, feats) if W == 0 else windowed(feats, W)
        run = imitate(model, env, lat)
        ret = float(np.sum(run.rewards[:run.survived_steps])) / max(run.clip_steps, 1)
        er = returns.get(name)
        rec[str(W)] = [round(run.normalized_length, 4), None if er is None else round(ret / er, 4)]
    res.append(rec); print(json.dumps(rec), flush=True)
json.dump(res, open(sys.argv[2], 'w'))
