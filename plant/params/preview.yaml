# Road preview sensor (issue 17 item 3b): camera or lidar looking at the road ahead of the
# front axle. Every value: {value, unit, source}, as in sensors.yaml; checked by
# plant/preview.py (load_preview). The model (plant/preview.py, docs/preview.md):
#   profile i measured at t_i = i / update_rate: heights at s_j = j * spacing ahead of the
#   front axle, j = 0 .. floor(range / spacing), each plus N(0, height_noise^2); delivered at
#   t_i + latency; with probability dropout_probability the profile is invalid.
# This set fits the wire: dbc/truck_suspension.dbc carries at most 11 points per track and
# 5 profiles/s (RoadPreview1..4 at 200 ms), the rest of the 40 % bus budget (docs/preview.md).
name: look-ahead road preview, stereo camera class (11 points per track over 10 m, 5 Hz)
oracle: false
seed: 0

range: {value: 10.0, unit: m, source: "estimate: production road-scanning stereo cameras (e.g. Mercedes-Benz Magic Body Control) look some 15 m ahead; 10 m keeps at least 5 m (0.26 s at 70 km/h) of preview after the worst-case age of 0.255 s"}
spacing: {value: 1.0, unit: m, source: "estimate: the wire's 11 points per track over 10 m; resolves road waves down to 2 m (9.7 Hz at 70 km/h: the body modes and the axle hop's lower edge)"}
latency: {value: 0.05, unit: s, source: "estimate: one camera frame at 30 fps plus stereo matching on an embedded processor"}
update_rate: {value: 5.0, unit: Hz, source: "estimate: the wire's 5 profiles/s (200 ms cycle of RoadPreview1..4, docs/preview.md); the camera itself runs faster"}
height_noise: {value: 0.003, unit: m, source: "estimate: 3 mm rms height error of a stereo camera at 5-10 m (depth error grows with distance squared; a few mm is the published order for road-surface reconstruction at that range)"}
dropout_probability: {value: 0.01, unit: "1", source: "estimate: 1 % of profiles unusable (spray, low sun, missing lidar returns)"}
