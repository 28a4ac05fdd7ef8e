# One process (the default): collection, Bellman updates and training are stages of one loop.
name: none                  # placement: none (one process), ray (the same components as Ray actors)
