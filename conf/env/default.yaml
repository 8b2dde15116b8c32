# The egg-stirring sim: every field of envs.config.EnvConfig (the schema) keeps its default here.
# Override on the command line, e.g.  env.n_particles=150 env.cook_speed=1.5 env.ingredient=corn
