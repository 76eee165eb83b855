"""`semsafe sim`: one in-process closed-loop run of a ground robot in a simulated scene."""


def add_parser(sub):
    p = sub.add_parser('sim', help='closed-loop run in a simulated scene (in-process, no DDS)',
                       description='Drive a ground robot (A* + pure pursuit + composite barrier '
                                   '+ CBF-QP) through a procedural scene in the in-process '
                                   'simulator, with ground-truth collision checking against the '
                                   'scene meshes; prints the run summary.')
    src = p.add_mutually_exclusive_group()
    src.add_argument('--scene', help='scene directory written by "semsafe scene"')
    src.add_argument('--kind', default='room', choices=['room', 'corridor', 'office', 'hall'],
                     help='generate a scene of this kind (default room)')
    p.add_argument('--seed', type=int, default=0, help='scene seed (default 0)')
    p.add_argument('--dynamics', default='unicycle', choices=['unicycle', 'ackermann'],
                   help='robot model (default unicycle)')
    p.add_argument('--steps', type=int, default=1200, help='maximum steps (default 1200)')
    p.add_argument('--dt', type=float, default=0.05, help='period [s] (default 0.05)')
    p.add_argument('--epsilon', type=float, default=0.1, help='AV@R level (default 0.1)')
    p.add_argument('--robot-radius', type=float, default=0.2, help='[m] (default 0.2)')
    p.add_argument('--delay', type=float, default=0.0, help='actuator delay [s] (default 0)')
    p.add_argument('--geometric', action='store_true', help='kappa = 1 (no semantics)')
    p.add_argument('--trajectory-out', help='CSV of t,x,y,z,yaw,h_s,clearance')
    p.add_argument('--plot', help='PNG of the trajectory over the scene and h_s over time')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def run(args):
    import json
    import numpy as np
    from semsafe_ros.experiments.closed_loop import LoopParams, draw_scene, run_loop
    from semsafe_ros.sim.scenes import Scene, make_scene
    if args.steps <= 0 or not args.dt > 0:
        raise ValueError('--steps and --dt must be positive')
    scene = Scene.load(args.scene) if args.scene else make_scene(args.kind, args.seed)
    lp = LoopParams(dynamics=args.dynamics, dt=args.dt, steps=args.steps, epsilon=args.epsilon,
                    robot_radius=args.robot_radius, actuator_delay=args.delay,
                    semantic=not args.geometric, seed=args.seed)
    r = run_loop(scene, lp)
    if args.trajectory_out:
        h = np.r_[np.nan, r.h_s]
        c = np.r_[np.nan, r.clearance]
        with open(args.trajectory_out, 'w') as f:
            f.write('t,x,y,z,yaw,h_s,clearance\n')
            for k in range(len(r.t)):
                f.write(','.join(f'{v:.6g}' for v in [r.t[k], *r.pose[k], h[k], c[k]]) + '\n')
    if args.plot:
        from semsafe_ros.experiments.common import pyplot
        plt = pyplot()
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
        draw_scene(a, scene, alpha=0.6)
        a.plot(r.plan[:, 0], r.plan[:, 1], 'k--', lw=0.8, label='A* plan')
        a.plot(r.pose[:, 0], r.pose[:, 1], 'tab:blue', lw=1.5, label='executed')
        a.legend(fontsize=7)
        b.plot(r.t[1:], r.h_s, label='h_s (bound_low)')
        b.plot(r.t[1:], r.clearance, label='ground-truth clearance [m]')
        b.axhline(0, color='k', lw=0.5)
        b.set_xlabel('t [s]')
        b.legend()
        fig.savefig(args.plot, dpi=110, bbox_inches='tight')
    if args.json:
        print(json.dumps(r.summary))
    else:
        for k, v in r.summary.items():
            print(f'{k:>22}: {v}')
    return 0
