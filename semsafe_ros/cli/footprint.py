"""`semsafe footprint`: the barrier node's body balls for a car of given dimensions."""


def add_parser(sub):
    p = sub.add_parser(
        'footprint', help="the barrier node's body_offsets and robot_radius for a car's outline",
        description="Cover a car's length x width rectangle with balls on its axis "
                    '(control.body.CarFootprint, what the simulator checks too) and print '
                    "the barrier node's parameters: robot_radius, the balls' radius, and "
                    'body_offsets, their centres ahead of the odometry origin (base_link, '
                    'the rear axle on most cars). Paste them into config/semsafe.yaml.')
    p.add_argument('--length', type=float, required=True, help='bumper to bumper [m]')
    p.add_argument('--width', type=float, required=True, help='[m]')
    p.add_argument('--rear-overhang', type=float, default=0.0,
                   help='rear edge behind the odometry origin [m] (default 0)')
    p.add_argument('--balls', type=int, default=None,
                   help='number of balls (default ceil(length / width)); more balls hug the '
                        'rectangle closer, each one more barrier evaluation per state')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import json
    import sys

    from semsafe_ros.control.body import CarFootprint
    try:
        fp = CarFootprint(args.length, args.width, args.rear_overhang, args.balls)
    except ValueError as e:
        print(f'semsafe footprint: {e} (need length, width > 0, 0 <= rear-overhang < length, '
              f'balls >= 1)', file=sys.stderr)
        return 2
    offsets = [round(float(d), 4) for d in fp.offsets]
    radius = round(fp.ball_radius + 5e-5, 4)           # rounded up: the balls still cover
    # how far the balls reach beyond the rectangle: the conservatism of the cover
    excess = fp.ball_radius - 0.5 * fp.width
    out = {'robot_radius': radius, 'body_offsets': offsets, 'balls': fp.count,
           'front_reach': round(float(fp.offsets[-1]) + fp.ball_radius, 4),
           'side_excess': round(excess, 4)}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f'# car {args.length:g} x {args.width:g} m, rear edge {args.rear_overhang:g} m behind '
          f'the odometry origin: {fp.count} balls of radius {radius:g} m, reaching '
          f'{out["front_reach"]:g} m ahead, {excess:.3f} m beyond the sides')
    print('barrier_node:\n  ros__parameters:')
    print(f'    robot_radius: {radius}')
    print(f'    body_offsets: [{", ".join(str(d) for d in offsets)}]')
    return 0
