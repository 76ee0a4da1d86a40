"""robosuite environments, scripted demonstrators and the closed-loop evaluator."""
