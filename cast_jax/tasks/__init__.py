"""Model families the trainer can train: each is a `Task` (see base.py)."""
