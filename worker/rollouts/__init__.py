"""Controllers on courses: episodes to scores, and a job batch to its results.

``policy`` is the controller's batched forward pass, ``lockstep`` steps K episodes
together, ``rollout`` turns parameters and courses into results, ``perturbed``
rebuilds an ES step's mirrored perturbations from the noise table, and ``jobs`` runs
one batch of protocol jobs, without any network.
"""
