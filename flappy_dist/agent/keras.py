"""The authors' Keras weights (``.h5``, as in flappy-bird-gymnasium 0.4.0) in our model.

The files hold weights only. The architecture is read from them: T from the position
embedding, sizes from the kernels, the block count from the ``encoder*`` groups, the reduction
from the layer after the encoders (global average or max pooling, or a ``lambda`` that takes the
last frame). Keras kernels are (in, out); torch's Linear keeps (out, in).
"""

import pathlib
import re

import numpy as np
import torch

from flappy_dist.agent.model import MotionTransformer
from flappy_dist.config import ModelConfig

REDUCTION_LAYERS = {
    "global_average_pooling1d": "avg",
    "global_max_pooling1d": "max",
    "lambda": "last",
}


class KerasWeightsError(ValueError):
    """A file that is not one of the motion-transformer weight files."""


def _numbered(names, prefix: str) -> list[str]:
    """Names ``prefix`` or ``prefix_N``, in Keras' creation order (N ascending, none first)."""
    pattern = re.compile(rf"{re.escape(prefix)}(?:_(\d+))?$")
    found = [(int(m.group(1) or 0), n) for n in names if (m := pattern.match(n))]
    return [n for _, n in sorted(found)]


def read_h5(path) -> tuple[dict[str, np.ndarray], list[str]]:
    """Every weight of the file by its path (without ``:0``), and the layer names in order."""
    try:
        import h5py
    except ImportError:
        raise KerasWeightsError(
            "reading Keras .h5 weights needs h5py: pip install 'flappy-dist[keras]'"
        ) from None
    weights = {}
    try:
        with h5py.File(path, "r") as f:
            layers = [n.decode() if isinstance(n, bytes) else n for n in f.attrs["layer_names"]]
            f.visititems(
                lambda name, obj: (
                    weights.__setitem__(name.removesuffix(":0"), obj[()])
                    if isinstance(obj, h5py.Dataset)
                    else None
                )
            )
    except (OSError, KeyError) as error:
        raise KerasWeightsError(f"{path}: not a Keras weights file ({error})") from None
    return weights, layers


def load_keras_weights(path) -> MotionTransformer:
    """Our MotionTransformer holding the weights of a Keras ``.h5`` file; forward (B, T, 180)
    -> (B, 2) Q-values."""
    weights, layers = read_h5(path)
    try:
        return _build(weights, layers)
    except (KeyError, StopIteration, ValueError) as error:
        raise KerasWeightsError(
            f"{path}: not a motion-transformer weights file (missing or odd {error})"
        ) from None


def _build(weights: dict[str, np.ndarray], layers: list[str]) -> MotionTransformer:
    w = weights
    embed = "positional_embedding/positional_embedding"
    encoders = _numbered(layers, "encoder")
    reduction = next(REDUCTION_LAYERS[n] for n in layers if n in REDUCTION_LAYERS)
    heads_v, heads_a = _numbered(layers, "dense")[-2:]
    first = f"{encoders[0]}/{encoders[0]}"
    mha = _numbered(
        {k.split("/")[2] for k in w if k.startswith(first + "/")}, "multi_head_attention"
    )
    _, num_heads, head_dim = w[f"{first}/{mha[0]}/query/kernel"].shape
    _, frames, embed_dim = w[f"{embed}/position"].shape
    mlp_width = w[f"{first}/{_numbered(_group_names(w, first), 'dense')[0]}/kernel"].shape[1]
    config = ModelConfig(
        frames=frames,
        embed_dim=embed_dim,
        num_heads=num_heads,
        head_dim=head_dim,
        num_layers=len(encoders),
        ff_mult=mlp_width // embed_dim,
        reduction=reduction,
    )
    model = MotionTransformer(config)
    state = {
        "embed.weight": w[f"{embed}/dense/kernel"].T,
        "embed.bias": w[f"{embed}/dense/bias"],
        "position": w[f"{embed}/position"],
        "value.weight": w[f"{heads_v}/{heads_v}/kernel"].T,
        "value.bias": w[f"{heads_v}/{heads_v}/bias"],
        "advantage.weight": w[f"{heads_a}/{heads_a}/kernel"].T,
        "advantage.bias": w[f"{heads_a}/{heads_a}/bias"],
    }
    for i, encoder in enumerate(encoders):
        group = f"{encoder}/{encoder}"
        names = _group_names(w, group)
        (attention,) = _numbered(names, "multi_head_attention")
        norm_1, norm_2 = _numbered(names, "layer_normalization")
        dense_in, dense_out = _numbered(names, "dense")
        b, a = f"blocks.{i}", f"{group}/{attention}"
        for ours, theirs in (("query", "query"), ("key", "key"), ("value", "value")):
            state[f"{b}.{ours}.weight"] = w[f"{a}/{theirs}/kernel"].reshape(embed_dim, -1).T
            state[f"{b}.{ours}.bias"] = w[f"{a}/{theirs}/bias"].reshape(-1)
        state[f"{b}.attention_output.weight"] = (
            w[f"{a}/attention_output/kernel"].reshape(-1, embed_dim).T
        )
        state[f"{b}.attention_output.bias"] = w[f"{a}/attention_output/bias"]
        for ours, theirs in (("attention_norm", norm_1), ("mlp_norm", norm_2)):
            state[f"{b}.{ours}.weight"] = w[f"{group}/{theirs}/gamma"]
            state[f"{b}.{ours}.bias"] = w[f"{group}/{theirs}/beta"]
        for ours, theirs in (("mlp_in", dense_in), ("mlp_out", dense_out)):
            state[f"{b}.{ours}.weight"] = w[f"{group}/{theirs}/kernel"].T
            state[f"{b}.{ours}.bias"] = w[f"{group}/{theirs}/bias"]
    model.load_state_dict({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()})
    return model.eval()


def _group_names(weights, group: str) -> set[str]:
    return {k[len(group) + 1 :].split("/")[0] for k in weights if k.startswith(group + "/")}


def paper_weights_path(name: str) -> pathlib.Path:
    """The file of ``paper:NAME`` in the installed flappy-bird-gymnasium (the paper extra)."""
    try:
        import importlib.util

        spec = importlib.util.find_spec("flappy_bird_gymnasium")
    except ImportError:
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise KerasWeightsError(
            f"paper:{name} needs the authors' package: pip install 'flappy-dist[paper]' "
            "(flappy-bird-gymnasium==0.4.0)"
        )
    folder = pathlib.Path(spec.submodule_search_locations[0]) / "assets" / "model"
    path = folder / f"{name}.h5"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("LIDAR_*.h5"))
        raise KerasWeightsError(f"paper:{name}: no such weights; known: {', '.join(known)}")
    return path
