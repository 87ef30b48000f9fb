"""Evaluation: replaying .scn files with the plugin advising (evaluate.py), the fast backend's episodes
(fast.py), Ray tasks (ray.py) and re-flying published rows (verify.py)."""
