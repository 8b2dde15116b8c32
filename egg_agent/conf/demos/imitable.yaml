# @package collect.expert
# Demos a regression policy can imitate (envs.expert.ExpertConfig fields): a consistent start (the
# approach reaches the rim on the arm's side, one counter-clockwise rim circle; which start a demo takes
# is not visible in the observations, so varied starts average out and drove the blade onto the rim)
# and the regular rose stroke pattern (the egg decides only when to go home), sweeping 8 mm above the
# floor and 4 cm inside the wall (room for the policy's errors: a 3 mm sweep pressed into the floor).
approach_angle_deg: [-130, -105]
rim_direction: 1
rim_circles: [1, 1]
stroke_pattern: rose
stir_height: 0.008
reach_margin: 0.04
