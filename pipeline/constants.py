"""Physical constants shared by the simulator and the estimators."""

GRAVITY = 9.80665  # m/s^2, standard gravity; world ENU has gravity (0, 0, -GRAVITY)
