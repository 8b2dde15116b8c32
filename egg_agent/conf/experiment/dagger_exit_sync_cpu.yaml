# @package _global_
# dagger_exit_time_cpu with the relabelling expert's exit synced to the policy's own exit flag (not in the paper;
# issue 18): train.dagger.exit_from=policy. In dagger_exit_time_cpu the rounds' flag in T[t] came from the
# relabeller's own decision to go home, which differed from the policy's detector by up to 240 steps, so the
# rounds taught "go home" without the flag and "keep stirring" on the policy's way home. Here the relabeller goes
# home when the policy's flag is set and never before: the rounds teach the strokes and the way home as the
# flag's consequence, and the exit stays the demo-fitted detector's. Apply it to a finished exit_flag_time_cpu run
# with train.resume=<that run>.
defaults:
  - dagger_exit_time_cpu
name: dagger_exit_sync_cpu
train:
  dagger:
    exit_from: policy
