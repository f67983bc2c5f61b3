"""The experiment layer: rollouts of policies, dataset collection, evaluation and its figures, the paper's
reproduction, the fidelity study, the physics suite, the set-up demo and their Ray tasks."""
