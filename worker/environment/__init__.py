"""What an agent sees: the gymnasium environments, their reward, and their pictures.

``env`` is ``poet/ObstacleCourse-v0`` (one walker, ``episode`` its step and reward),
``walker_rows`` computes the same episodes for K walkers as arrays, ``vector_env``
offers those through gymnasium's vector API, and ``render`` draws a course.
"""
