"""The whole job: run configuration, training, evaluation, experiments and their plots."""
