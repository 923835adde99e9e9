"""The paper's control experiments, each one ``poet-coordinator --experiment`` command.

- ``es_alone``: ES alone on a target (the comparison with ES: 5 runs, 16,000 ES steps).
- ``direct_path``: the direct-path curriculum-building control and its sequence of environments.
- ``closest``: what a direct-path run reports, the closest environment it reached and the closest it solved.
- ``lineage``: that control's budget, the ES steps POET spent on the target's line of ancestors.
- ``target``: the target, from a POET run's database or given on the command line.
- ``runner``: the rounds: one ES step of every unfinished run per round trip, committed per round.
- ``store``: the experiment's database (the tables the statistics and the report read).
- ``progress``: the progress lines.
- ``cli``: the command's flags, checks and start.

POET without transfer is a POET run setting (``--transfer off``, ``coordinator.config``).
"""
