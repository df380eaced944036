"""The learner: buffers, demonstrations, the reward classifier, checkpoints, episode logs and
the split actor/learner."""
