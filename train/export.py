"""`imaginejax export RUN_DIR --which best|latest|ITER --out FILE`: a trained agent in the original PyTorch layout.

The file is what the original code's `Seq2SeqAgent.save` writes and `--resume_file` loads:
{'vln_bert': {'epoch', 'state_dict' (keys vln_bert.*), 'optimizer': {}}, 'critic': {...}}, with epoch =
iteration + 1 (the original's load() resumes at epoch - 1). `checkpoints_convert import FILE` gives the
same parameters back bit for bit. RUN_DIR may also be a converted model folder or an original checkpoint.

The critic: the run's (HAMT trains one) or the model folder's, written as it is. DUET never trains one,
but the original load() reads a 'critic' entry unconditionally, so without one a freshly initialised
critic of the original's hard-coded shape, Linear(768, 512) + Linear(512, 1) (torch's default init
distribution, seed 0), is written and said so; --no-critic leaves it out.
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib

import numpy as np

from imaginejax.errors import CheckpointError

# The original Critic: state2value = Linear(768, 512), ReLU, Dropout, Linear(512, 1), whatever the hidden size.
ORIGINAL_CRITIC_SIZES = (768, 512)


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="a run's (or model folder's) parameters in the original PyTorch layout",
                              description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)



def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help="a training run's workdir (holds checkpoints/), a converted model folder or an original "
                        "checkpoint file")
    p.add_argument("--which", default="best",
                   help="for a run workdir: best (highest validation score) | latest | an iteration number")
    p.add_argument("--out", required=True, metavar="FILE", help="the checkpoint file to write (e.g. best_val_unseen)")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    p.add_argument("--member", type=int, default=None, help="for a sweep run: the member to export (0-based; required for a sweep run, refused otherwise)")
    p.add_argument("--num-heads", type=int, default=None,
                   help="for an original checkpoint file: attention heads (default: a config.json beside it, "
                        "else hidden / 64)")
    p.add_argument("--no-critic", action="store_true",
                   help="write no critic when the source has none (the original load() then refuses the file)")


def placeholder_critic(seed: int = 0) -> dict:
    """A critic as the original builds it before training: torch's default Linear init
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases, from numpy's generator `seed`."""
    rng = np.random.default_rng(seed)

    def linear(d_in, d_out):
        bound = 1.0 / np.sqrt(d_in)
        return {"kernel": rng.uniform(-bound, bound, (d_in, d_out)).astype(np.float32),
                "bias": rng.uniform(-bound, bound, (d_out,)).astype(np.float32)}

    d_in, d_hidden = ORIGINAL_CRITIC_SIZES
    return {"hidden": linear(d_in, d_hidden), "value": linear(d_hidden, 1)}


def export_agent(agent, out: str | pathlib.Path, *, critic: str = "auto") -> dict:
    """Write `agent` (a `imaginejax.train.agent_checkpoint.LoadedAgent`) to `out` in the original layout, atomically.

    critic: 'auto' (the agent's, else a placeholder), 'none' (the agent's, else none). -> a summary dict.
    """
    out = pathlib.Path(out)
    weights = agent.critic
    placeholder = False
    if weights is None and critic == "auto":
        weights, placeholder = placeholder_critic(), True
    epoch = (agent.iteration or 0) + 1
    if agent.model == "duet":
        # lazy, heavy: the converters import jax; `imaginejax --help` imports this module
        from imaginejax.checkpoints_convert.duet import export_duet_checkpoint

        export_duet_checkpoint(out, agent.params, agent.config, weights, epoch=epoch)
    elif agent.model == "hamt":
        from imaginejax.checkpoints_convert.hamt import export_hamt_checkpoint   # lazy, heavy: jax (as above)

        config = agent.config
        if weights is not None:  # the critic's own sizes (a HAMT of another hidden size keeps 768 -> 512)
            d_in, d_hidden = np.shape(weights["hidden"]["kernel"])
            config = dataclasses.replace(config, critic_input_size=int(d_in), critic_hidden_size=int(d_hidden))
        export_hamt_checkpoint(agent.params, weights, config, out, epoch=epoch)
    else:
        raise CheckpointError(f"{agent.source}: unknown model kind {agent.model!r}")
    import jax   # lazy, heavy: kept out of `imaginejax --help`

    leaves = jax.tree_util.tree_leaves(agent.params)
    return {"out": str(out), "family": agent.family, "model": agent.model, "task": agent.task,
            "iteration": agent.iteration, "epoch": epoch, "tensors": len(leaves),
            "values": sum(int(np.size(x)) for x in leaves),
            "critic": None if weights is None else ("placeholder" if placeholder else "from the source"),
            "critic_shape": None if weights is None else list(np.shape(weights["hidden"]["kernel"])),
            "source": agent.source}


def run(args: argparse.Namespace) -> int:
    from imaginejax.train.agent_checkpoint import load_agent   # lazy, heavy: jax, kept out of `imaginejax --help`

    out = pathlib.Path(args.out)
    if out.exists() and not args.overwrite:
        raise CheckpointError(f"{out}: exists (use --overwrite to replace it)")
    if out.is_dir():
        raise CheckpointError(f"{out}: is a directory; --out names the checkpoint file to write")
    agent = load_agent(args.run_dir, which=args.which, num_heads=args.num_heads, member=args.member)
    info = export_agent(agent, out, critic="none" if args.no_critic else "auto")
    it = "" if info["iteration"] is None else f" iteration {info['iteration']},"
    if info["critic"] is None:
        critic = "no critic"
    elif info["critic"] == "placeholder":
        critic = ("critic: none in the source, wrote a freshly initialised Linear(768, 512) + Linear(512, 1) "
                  "(seed 0; the original load() needs one)")
    else:
        critic = f"critic {'x'.join(map(str, info['critic_shape']))} from the source"
    print(f"{info['family']} ({info['task']}){it} {info['tensors']} tensors ({info['values']:,} values), {critic}; "
          f"epoch {info['epoch']} -> {out}")
    print(f"from {info['source']}")
    return 0
