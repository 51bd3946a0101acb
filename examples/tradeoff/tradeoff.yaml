# Trade-off study (truck-hil campaign tradeoff, docs/tradeoff.md): 1-D lines through each
# family's tuned setting on the random road, loaded truck, every setting on every seed and
# paired with the passive truck on the same seed.
# (In its own folder: examples/*.yaml are campaign specs, tests/hil/test_campaign.py checks them.)
name: tradeoff
seeds: 0-2
road: {road_class: B, speed: 70, duration: null, params: null}  # duration null: the 50 s road
quick: {seeds: 0, duration: 10, values: 3}                       # what --quick runs
families:
  # The MPC (controller/mpc/formulation.py TUNED_WEIGHTS: u 1, tire (2.5, 2.5, 1, 1),
  # cab_z_acc 5, bpillar_z_wk 30, bpillar_x_wd 18); each line moves one weight.
  - family: mpc
    controller: mpc
    options: {preset: tuned}
    lines:
      - {knob: weights.bpillar_z_wk, values: [10, 20, 30, 45, 60]}
      - {knob: weights.bpillar_x_wd, values: [0, 9, 18, 27, 36]}
      - {knob: weights.cab_z_acc, values: [0, 2.5, 5, 10, 18]}
      - {knob: weights.tire, relative: true, values: [0.25, 0.5, 1, 2, 4]}  # x the preset's
      - {knob: weights.u, values: [0.25, 0.5, 1, 2, 4]}
  # The baselines (tuned gains: controller/baselines/*.py, docs/baselines.md). Gains in
  # N s/m as ratios to the passive damping of 15 kNs/m (scale), sh-add's crossover in Hz.
  - family: skyhook
    controller: skyhook
    lines:
      - {knob: options.c_sky, scale: 15000, values: [2, 4, 6, 8, 12]}       # tuned 8
  - family: groundhook
    controller: groundhook
    options: {c_p: 22500}                                                  # tuned 1.5 x
    lines:
      - {knob: options.c_gnd, scale: 15000, values: [2, 4, 8, 12, 16]}      # tuned 12
  - family: hybrid
    controller: hybrid
    options: {alpha: 0.9}
    lines:
      - {knob: options.gain, scale: 15000, values: [2, 4, 6, 8, 12]}        # tuned 6
  - family: sh-add
    controller: sh-add
    lines:
      - {knob: options.alpha, scale: 6.283185307179586, values: [1, 1.5, 2, 3, 4, 6]}  # 2 Hz
  - family: clipped-lq
    controller: clipped-lq
    lines:
      - {knob: options.rho, values: [0.35, 0.5, 0.85, 1.4, 2.0]}            # tuned 0.85
  # The physical reference: the same LQ design driving an ideal force actuator (the plant's
  # active damper: same lag, +-f_max, no passivity limit; offline only).
  - family: active-lq
    controller: active-lq
    reference: true       # drawn, not in the Pareto front
    lines:
      - {knob: options.rho, values: [0.35, 0.5, 0.85, 1.4, 2.0]}            # default 0.85
  # The MPC with road preview (controller/mpc/formulation.py PREVIEW_WEIGHTS: bpillar_z_wk 20,
  # bpillar_x_wd 9, the rest as tuned; 0.3 s of preview, DAQP): the look-ahead sensor of
  # plant/params/preview.yaml, and the oracle (the exact road ahead: the semi-active bound).
  - family: mpc-preview
    controller: mpc-preview
    options: {preset: preview}
    lines:
      - {knob: weights.bpillar_z_wk, values: [10, 15, 20, 30]}
      - {knob: weights.bpillar_x_wd, values: [4.5, 9, 18]}
      - {knob: weights.tire, relative: true, values: [0.5, 1, 2]}
  - family: mpc-oracle    # the semi-active bound: knows the road ahead
    controller: mpc-oracle
    reference: true
    options: {preset: preview}
    lines:
      - {knob: weights.bpillar_z_wk, values: [10, 15, 20, 30]}
      - {knob: weights.bpillar_x_wd, values: [4.5, 9, 18]}
      - {knob: weights.tire, relative: true, values: [0.5, 1, 2]}
