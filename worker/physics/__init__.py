"""The simulation: a course's geometry, its Box2D world with the walker, and the Box2D tricks.

``course`` builds the static geometry from an (encoding, seed) pair; ``walker_world``
puts it and gymnasium's bipedal walker in one Box2D world; ``contact_flags`` and
``lidar`` replace the Python callbacks Box2D would make every step; ``box2d_memory``
and ``world_arrays`` read and write K worlds' bodies straight in Box2D's memory.
"""
