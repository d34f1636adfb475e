"""bf16 training (``TrainConfig.compute_dtype='bfloat16'``) multiplies in bf16: ``train/loop.py`` casts the
parameters and the batch, and every dense layer and attention multiplies in its weights' dtype, so an input
that is still float32 (the view-feature table, the angle and GraphMap features computed in the step, the
additive masks) no longer promotes a matmul, and everything after it, to float32. The program is lowered,
not compiled: what is checked is the dtype of each ``dot_general`` JAX emits, with its source location."""
import re

import jax
import optax
import pytest

from imaginejax.train import loop, wiring
from imaginejax.train.configs import get_experiment

# the only float32 matmul kept on purpose: DUET's logit fusion scatters the local logits onto the GraphMap
# nodes with a one-hot matmul of the (float32) logits, an exact selection
FLOAT32_ON_PURPOSE = ("fuse_logits",)

pytestmark = pytest.mark.slow   # two sample-world setups and two whole train steps lowered (~30 s)

_LOC = re.compile(r"^(#loc\d+) = loc\((.*)\)$", re.M)
_DOT = re.compile(r"stablehlo\.dot_general.*->\s*tensor<[^>]*?x?([a-z]+\d+)>.*loc\((#loc\d+)\)")


def matmuls_by_dtype(lowered_text: str) -> dict[str, list[str]]:
    """dtype -> the project functions on each of its dot_generals' call stacks (innermost first)."""
    locs = dict(_LOC.findall(lowered_text))

    def resolve(loc: str) -> str:
        for _ in range(64):   # callsite and fused locations refer to other #locN entries
            ids = re.findall(r"#loc\d+", loc)
            if not ids:
                break
            for i in ids:
                loc = loc.replace(i, locs.get(i, ""), 1)
        return loc

    out: dict[str, list[str]] = {}
    for line in lowered_text.splitlines():
        m = _DOT.search(line)
        if m:
            out.setdefault(m.group(1), []).append(" ".join(re.findall(r'"([^"/]+)"\(', resolve(m.group(2)))))
    return out


@pytest.mark.parametrize("name", ["duet_imagine_sample", "hamt_imagine_sample"])
def test_bfloat16_training_step_multiplies_in_bfloat16(name):
    setup = wiring.setup(get_experiment(name))
    optimizer = optax.sgd(0.1)
    step = loop.make_train_step(setup.loss_fn, optimizer, compute_dtype="bfloat16", with_device_inputs=True)
    state = loop.TrainState(0, setup.init_params, optimizer.init(setup.init_params))
    text = jax.jit(step).lower(state, setup.data.batch(0, 1), 0, setup.device_inputs).as_text(debug_info=True)
    dots = matmuls_by_dtype(text)
    assert set(dots) <= {"bf16", "f32"}, sorted(dots)
    assert len(dots["bf16"]) > 100                                  # forward and backward of every layer
    kept = [stack for stack in dots.get("f32", []) if not any(f in stack for f in FLOAT32_ON_PURPOSE)]
    assert kept == [], kept[:10]
