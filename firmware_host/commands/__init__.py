"""The `towerwatch` subcommands, one module per verb, each with ``register(subparsers)``
(firmware_host/cli.py lists them): config, calibrate, bench, kitti, replay, eval, run, monitor
(and remote-config), status, models. `towerwatch sim` is sim/cli.py."""
