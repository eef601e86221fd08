"""Average the weights of several checkpoints of one run into a new policy folder (a crude stochastic weight
average), to test whether the noise of the weights between checkpoints is what makes their success swing.

    python docs/study/round10/average_checkpoints.py OUT CKPT_DIR [CKPT_DIR ...]

Each CKPT_DIR is a `pretrained_model` folder; OUT gets a copy of the last one (config, processors) with
model.safetensors replaced by the element-wise mean of the floating-point tensors (integer buffers such as
BatchNorm's num_batches_tracked are the last checkpoint's). Evaluate OUT with lerobot-eval like any checkpoint.
"""
import shutil
import sys
from pathlib import Path

from safetensors.torch import load_file, save_file

out, ckpts = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
if len(ckpts) < 2:
    sys.exit("give OUT and at least two checkpoint folders")
states = [load_file(str(c / "model.safetensors")) for c in ckpts]
last = states[-1]
if any(s.keys() != last.keys() for s in states):
    sys.exit("the checkpoints hold different tensors; they are not from one model")
shutil.copytree(ckpts[-1], out)
mean = {
    k: (sum(s[k].float() for s in states) / len(states)).to(v.dtype) if v.is_floating_point() else v
    for k, v in last.items()
}
save_file(mean, str(out / "model.safetensors"), metadata={"format": "pt"})
print(f"{out}: mean of {len(ckpts)} checkpoints, {len(mean)} tensors")
