# The oracle preview (issue 17: the semi-active bound mpc-oracle): the true road ahead of the
# front axle at every control instant, no latency, no noise, never invalid. latency,
# update_rate, height_noise and dropout_probability are ignored when oracle is true; range and
# spacing set the points. Offline only: the wire carries at most 5 profiles/s.
name: oracle preview (exact road ahead, every cycle)
oracle: true
seed: 0

range: {value: 40.0, unit: m, source: "estimate: the MPC's 2 s output horizon at 70 km/h (38.9 m)"}
spacing: {value: 0.25, unit: m, source: "estimate: 4 points per the shortest 1 m road wave that the truck's axle hop responds to at 70 km/h"}
latency: {value: 0.0, unit: s, source: "oracle: none"}
update_rate: {value: 200.0, unit: Hz, source: "oracle: ignored (a profile at every call)"}
height_noise: {value: 0.0, unit: m, source: "oracle: none"}
dropout_probability: {value: 0.0, unit: "1", source: "oracle: none"}
