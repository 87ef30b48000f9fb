"""Learning: policies (policy.py), their checkpoint files (policy_file.py without torch, checkpoint.py),
PPO (ppo.py) and the trainer (train.py)."""
