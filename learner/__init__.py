"""dslp learner: datasets from the replay, augmentation, objectives, training, evaluation, weights."""
