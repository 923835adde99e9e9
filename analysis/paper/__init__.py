"""The paper's experiments, analysed: what POET's runs and the control experiments show.

- ``experiment_db``: reading an experiment database (ES alone, the direct-path control).
- ``coverage``: Table 2 classes sampled uniformly, coverage, and the classes a run solved.
- ``statistics``: the paper's significance tests (scipy.stats), honest about tiny samples.
- ``report``: ``poet report`` over several runs and experiments: one HTML page.
"""
