"""Closed-loop evaluation and deployment measurements: rollouts, paired statistics, latency.

- :mod:`.policy`: a model directory (teacher, pruned or recovered student) run as deployed.
- :mod:`.rollout`: episodes from a fixed seeded list of initial states, outcomes as CSV and JSON.
- :mod:`.stats`: McNemar's exact test on paired outcomes, and the clustered t-test.
- :mod:`.latency`: one policy query's latency and memory, teacher against student.
- :mod:`.libero`: the LIBERO worlds through lerobot's own env (needs hf-libero and its assets).
"""

__all__: list[str] = []
