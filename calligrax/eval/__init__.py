"""Closed-loop evaluation over perturbation seeds: agents, episodes, report, video, the run."""
