# truck-hil controller daemon: configuration for the container image and the systemd unit
# (installed as /etc/truck-hil/controller.yaml). Only keys that differ from the daemon's
# defaults or matter for deployment are listed; every key with its meaning and default is in
# docs/daemon.md. Command-line options (and the container's TRUCK_HIL_* variables, see
# deploy/docker-entrypoint.sh) override these values.
bus:
  interface: socketcan   # python-can interface; vcan0 for HIL, can0 on the truck
  channel: vcan0
  bitrate: null          # set for hardware interfaces (e.g. 500000); null for vcan
controller:
  name: mpc-daqp         # mpc-daqp (exact DAQP, the default), mpc (interior point), passive, ...
realtime:
  sched_fifo: false      # true needs CAP_SYS_NICE / LimitRTPRIO (warned and skipped if denied)
  priority: 50
observability:
  metrics_host: 127.0.0.1   # loopback only: the container HEALTHCHECK scrapes it there
  metrics_port: 9108
  log_level: info
  systemd_notify: true      # READY=1 / WATCHDOG=1 when $NOTIFY_SOCKET is set (systemd unit)
