"""sim_target: the simulated arm behind the bus (joint nodes, F/T node, plant, world)."""
