"""The agent: motion transformer, frame memory, policies, model files and the authors' weights."""

from flappy_dist.agent.keras import load_keras_weights
from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.weights import WeightsError, load_model

__all__ = ["FrameMemory", "MotionTransformer", "WeightsError", "load_keras_weights", "load_model"]
