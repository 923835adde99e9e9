"""POET itself, over the rollout service: the paper's Algorithms 1-4 and their ES.

``poet`` is the main loop (MUTATE_ENVS, EVALUATE_CANDIDATES, transfers),
``environments`` the pure environment-generation logic (mutation, novelty, the
minimal criterion), ``es`` and ``es_step`` the ES step, ``job_plan`` turns the
algorithm's requests into jobs, and ``commits`` holds an iteration until the results
it used are verified.
"""
