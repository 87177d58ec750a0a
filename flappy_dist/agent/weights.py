"""Model files: ours (``.pt``, learner checkpoints included) and the authors' (.h5, paper:NAME).

A model file is a torch pickle of plain data, ``{"model_config": {...}, "policy": state_dict}``;
a learner checkpoint holds the same two keys (``policy`` is its EMA network, what the actors
run) besides its training state. The same bytes are what the learner publishes to the actors.
An ensemble's file (``export-model`` of several sources) is ``{"members": [record, ...]}``.
"""

import dataclasses
import io
import pathlib

import torch

from flappy_dist.agent.ensemble import Ensemble
from flappy_dist.agent.keras import KerasWeightsError, load_keras_weights, paper_weights_path
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.config import ConfigError, ModelConfig


class WeightsError(ValueError):
    """A checkpoint that cannot be read as a model."""


def model_record(model: MotionTransformer | Ensemble) -> dict:
    if isinstance(model, Ensemble):
        return {"members": [model_record(member) for member in model.members]}
    return {"model_config": dataclasses.asdict(model.config), "policy": model.state_dict()}


def model_from_record(record: dict, where: str) -> MotionTransformer | Ensemble:
    if isinstance(record, dict) and "members" in record:  # an ensemble's file
        if not isinstance(record["members"], list):
            raise WeightsError(f"{where}: an ensemble's members are not a list")
        members = [
            model_from_record(r, f"{where}, member {i}") for i, r in enumerate(record["members"])
        ]
        try:
            return Ensemble(members).eval()
        except ValueError as error:
            raise WeightsError(f"{where}: {error}") from None
    try:
        model = MotionTransformer(ModelConfig(**record["model_config"]))
        model.load_state_dict(record["policy"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise WeightsError(f"{where}: not a flappy-dist model ({error})") from None
    return model.eval()


def to_bytes(model: MotionTransformer | Ensemble) -> bytes:
    buffer = io.BytesIO()
    torch.save(model_record(model), buffer)
    return buffer.getvalue()


def from_bytes(blob: bytes, where: str = "published weights") -> MotionTransformer:
    try:
        record = torch.load(io.BytesIO(blob), weights_only=True)
    except Exception as error:  # torch raises many kinds on a bad pickle
        raise WeightsError(  # torch's own message is advice about unpickling, not for users
            f"{where}: not a flappy-dist model or learner checkpoint (torch.load: "
            f"{type(error).__name__})"
        ) from None
    return model_from_record(record, where)


def load_model(spec: str) -> MotionTransformer:
    """The model of ``paper:NAME``, a Keras ``.h5`` file, one of our ``.pt`` files, or a run
    directory (its best.pt, else its newest checkpoint)."""
    try:
        if spec.startswith("paper:"):
            return load_keras_weights(paper_weights_path(spec.removeprefix("paper:")))
        path = pathlib.Path(spec)
        if path.is_dir():  # a run directory: its best, else its newest checkpoint
            found = [path / "best.pt", *sorted((path / "checkpoints").glob("learner-*.pt"))[-1:]]
            found = [f for f in found if f.is_file()]
            if not found:
                raise WeightsError(
                    f"checkpoint {spec}: a folder without best.pt or checkpoints/learner-*.pt"
                )
            path = found[0]
        if not path.is_file():
            raise WeightsError(f"checkpoint {spec}: no such file (or use paper:NAME)")
        if path.suffix == ".h5":
            return load_keras_weights(path)
        return from_bytes(path.read_bytes(), str(path))
    except (KerasWeightsError, ConfigError) as error:
        raise WeightsError(str(error)) from None
