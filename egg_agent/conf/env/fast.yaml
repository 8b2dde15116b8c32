# A small, fast variant of the egg sim for smoke runs and tests (fewer particles, faster cooking,
# shorter physics per control step). Fields: envs.config.EnvConfig.
n_particles: 40
sim_seconds_per_step: 0.1
cook_speed: 4.0
time_limit_steps: 150
