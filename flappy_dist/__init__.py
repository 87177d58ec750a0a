"""flappy-dist: a distributed actor-learner DQN that plays Flappy Bird from a LIDAR."""

__version__ = "0.1.0"
