# The baselines beside the MPC and the active bound on the five load cases, loaded and unloaded
# truck (docs/baselines.md, "Measured comparison"). The random road runs seeds 0-4 (mean and 95 %
# CI, each run paired with the passive truck on its own road); the bumps, braking and steering
# are deterministic and run once.
#   truck-hil campaign examples/campaign-baselines.yaml --out out/baselines
# 2 trucks x (5 seeds + 4 load cases) x (1 passive + 7 controllers) = 144 runs (about 15 min on
# one worker).
name: baselines
controllers: [skyhook, groundhook, hybrid, clipped-lq, sh-add, mpc, active-lq]
scenarios: [random-road, bump-single, bump-double, braking, steering]
seeds: 0-4
params:
  - null
  - plant/params/tractor_semitrailer_unloaded.yaml
report:
  metrics: [az_w_rms, ax_w_rms, ay_w_rms, tire_force_rms, roll_rms, pitch_rms, defl_ma_max]
  plots: false
