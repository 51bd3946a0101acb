"""``truck-hil codegen --out DIR [--solver daqp|ipm] [--design-params FILE] [--preset P]
[--float-tables] [--build] [--cross-cc CC --cross-flags F] [--estimator none|kalman [--sensors
FILE]]``: generate the MPC controller (solver, fallback, passivity check, CAN frames) as a C99
library, with ``--estimator kalman`` also the daemon's state estimator (docs/embedded-c.md).

--solver daqp (the default, mpc-daqp-c): the exact DAQP path with DAQP's C library in DIR/daqp
(fetched once from the package index, controller/codegen/daqp_source.py) and the interior point
as its fallback; ipm (mpc-c): the interior point alone, no third-party code."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("codegen", help="generate the MPC controller as portable C99",
                       description=__doc__)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--design-params", metavar="FILE",
                   help="design-model parameter YAML (default: the loaded truck)")
    p.add_argument("--params", metavar="FILE",
                   help="truck parameter YAML for the damper region (default: the loaded truck)")
    p.add_argument("--solver", default="daqp", choices=("daqp", "ipm"),
                   help="daqp (default: exact, warm-started DAQP with the interior point as its "
                        "fallback; docs/embedded-c.md) or ipm (the interior point alone, no "
                        "third-party code)")
    p.add_argument("--preset", default="tuned", choices=("tuned", "thesis"),
                   help="MPC settings preset (controller/mpc/formulation.py PRESETS)")
    p.add_argument("--float-tables", action="store_true",
                   help="store the large model tables as float (half the flash; arithmetic "
                        "stays double; forces then within ~0.2 N of Python, not 1e-5)")
    p.add_argument("--build", action="store_true",
                   help="also compile with gcc -std=c99 -Wall -Wextra -Werror -O2 and report "
                        "stack and static memory")
    p.add_argument("--cross-cc", metavar="CC",
                   help="also compile the objects with this cross compiler into DIR/target and "
                        "report the target's memory (e.g. arm-none-eabi-gcc)")
    p.add_argument("--cross-flags", default="", metavar="FLAGS",
                   help='target flags, e.g. "-mcpu=cortex-r5 -mfpu=vfpv3-d16 -mfloat-abi=hard"')
    p.add_argument("--estimator", default="none", choices=("none", "kalman"),
                   help="kalman: the library also gets the daemon's state estimator (Kalman "
                        "filter and kinematic front end, tsc_est.h) for the design model and "
                        "the sensor set (default: none, the MPC alone)")
    p.add_argument("--sensors", metavar="FILE",
                   help="sensor parameter YAML of the estimator (default "
                        "plant/params/sensors.yaml); with --estimator kalman")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.codegen import build, emit, export_controller, memory_report
    from controller.codegen.build import BuildError, cross_compile
    from controller.codegen.daqp_source import DaqpSourceError
    from controller.codegen.export import export_estimator
    from controller.estimation.online import make_estimator
    from controller.mpc.controller import make_mpc
    from plant.params import load_params
    from plant.sensors.params import load_sensors

    if args.sensors and args.estimator == "none":
        print("truck-hil codegen: --sensors needs --estimator kalman", file=sys.stderr)
        return 2
    try:
        params = load_params(args.params) if args.params else load_params()
        design = load_params(args.design_params) if args.design_params else None
        sensors = load_sensors(args.sensors) if args.estimator == "kalman" else None
    except (OSError, ValueError) as exc:
        print(f"truck-hil codegen: {exc}", file=sys.stderr)
        return 2
    ctrl = make_mpc(params, {"design_params": design, "preset": args.preset}, args.solver)
    data = export_controller(ctrl)
    est = None
    if sensors is not None:
        est = export_estimator(make_estimator(ctrl.design_params, sensors)[0])
    try:
        files = emit(data, args.out, table_type="float" if args.float_tables else "double",
                     estimator=est)
    except DaqpSourceError as exc:
        print(f"truck-hil codegen: {exc}", file=sys.stderr)
        return 1
    report: dict = {"out": str(args.out), "files": [f.name for f in files],
                    "dimensions": data.ints, "preset": args.preset, "solver": args.solver,
                    "tables": "float" if args.float_tables else "double"}
    if est is not None:
        report["estimator"] = {"kind": "kalman", "sensors": args.sensors or "default",
                               "dimensions": est.ints, "description": est.notes["settings"]}
    if args.build:
        try:
            lib = build(args.out)
        except BuildError as exc:
            print(f"truck-hil codegen: {exc}", file=sys.stderr)
            return 1
        mem = memory_report(args.out)
        report["library"] = str(lib)
        report["memory"] = mem.as_dict()
        (lib.parent / "memory.json").write_text(json.dumps(report["memory"], indent=2))
    tmem = None
    if args.cross_cc:
        try:
            tgt = cross_compile(args.out, args.cross_cc, tuple(args.cross_flags.split()))
        except (BuildError, OSError) as exc:
            print(f"truck-hil codegen: {exc}", file=sys.stderr)
            return 1
        size_tool = args.cross_cc[:-3] + "size" if args.cross_cc.endswith("gcc") else None
        tmem = memory_report(tgt, size=size_tool)
        report["target"] = {"cc": args.cross_cc, "flags": args.cross_flags,
                            "memory": tmem.as_dict()}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"generated {len(files)} files in {args.out}: {', '.join(report['files'])}")
    d = data.ints
    solver = (f"DAQP (<= {d['DAQP_MAX_ITER_CYCLE']} iterations a cycle, {d['DAQP_MAX_RESOLVES']} "
              f"re-solves) with the {d['N_ITER']}-iteration interior point as its fallback"
              if args.solver == "daqp" else f"{d['N_ITER']} Newton iterations")
    print(f"MPC: nx {d['NX']}, inputs {d['NU']}, passivity rows {d['NPASS']}, output rows "
          f"{d['NY4']}, rattle rows <= {d['RS_MAX']}, {solver}")
    if est is not None:
        print(f"estimator: {est.notes['settings']}; {est.ints['NREAD']} readings in, "
              f"{est.ints['NX']} states out (tsc_est.h)")
    if args.build:
        print(f"built {report['library']} (gcc -std=c99 -Wall -Wextra -Werror -O2)")
        print(mem.format())
    if tmem is not None:
        print(f"target ({args.cross_cc} {args.cross_flags}):")
        print(tmem.format().replace("  sizeof(tsc_ctx) (one controller instance, all working "
                                    "memory): 0", "  sizeof(tsc_ctx): see the host figure"))
    return 0
