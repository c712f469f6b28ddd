"""Multi-agent Double P-DQN: networks, replay buffer, losses, the jitted training loop, checkpoints."""
