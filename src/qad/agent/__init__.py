"""The agent between the environment and the network: the topological map each agent keeps (``map``) and the
one rollout loop of training and inference (``rollout``)."""
