"""python docs/probes/start_activation.py MODEL OUT.json: one-shot imitation as `npmp-studio eval`, but the actuators
start where the reference stage's feed-forward has them (references.h5 <clip>/npmp/act0, where the experts' nominals
start) instead of holding the first frame (`EVAL_CONFIG`): how much the decoder depends on the start it was run from."""
import json, sys
import h5py, torch
from npmp_studio.facade import DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY
from npmp_studio.model import imitation
from npmp_studio.model.train import load_model
from npmp_studio.sim import TrackingEnv
torch.set_num_threads(1)
with h5py.File(DEFAULT_REFERENCES, 'r') as f:
    feedforward_act0 = {name: f[name]['npmp/act0'][:].astype(float) for name in f.keys() if 'npmp/act0' in f[name]}
reset_holding = TrackingEnv.reset

def reset_on_feedforward(self, start_step=0):
    """the evaluation's reset, then (from the clip's start) the servos' activations set to the feed-forward's"""
    reset_holding(self, start_step)
    act0 = feedforward_act0.get(self.reference.name)
    if act0 is not None and start_step == 0:
        self.data.act[:] = act0
        self._forward_without_actuation()

TrackingEnv.reset = reset_on_feedforward  # a probe, not the evaluation: the package's reset is left as it is
model, _, _ = load_model(sys.argv[1])
out = imitation.evaluate_library(model, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, progress=False)
json.dump(out, open(sys.argv[2], 'w'), indent=1)
print(json.dumps(out['summary']))
