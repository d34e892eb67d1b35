"""DQN trainer (paper Section 4): replay, learner over the bus or in-process envs, evaluation, deployment."""
