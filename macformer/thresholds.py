"""The motion thresholds that the metrics, the training data, the baselines and the model share."""

MISS_THRESHOLD_M = 2.0  # Argoverse: an endpoint farther than this from the truth is a miss
STANDING_SPEED_MPS = 0.5  # below this an agent stands, and its measured velocity's direction is noise
TURN_DEG = 30.0  # a moving agent whose heading changes by more than this by the horizon turns
