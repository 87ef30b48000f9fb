"""Evaluation: .scn files read (scn.py), one episode replayed in BlueSky with the plugin advising (runner.py),
the process pool (pool.py), episodes.csv (results.py), the results table (tables.py) and the command (cli.py);
the fast backend's episodes (fast.py), Ray tasks (ray.py) and re-flying published rows (verify.py)."""
