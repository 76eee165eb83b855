"""`semsafe bag play|record|info`: MCAP bags without ros2cli (see semsafe_ros/ros/bag.py)."""
import argparse  # noqa: F401  (the only top-level import, keeps --help fast)


def add_parser(sub):
    p = sub.add_parser('bag', help='play, record or describe MCAP bags (no ros2cli needed)',
                       description='Play a bag by publishing its recorded CDR bytes paced by '
                                   'the recorded times, or record topics into an MCAP bag '
                                   '(zstd chunks). Foxglove and `ros2 bag` open the same files.')
    bsub = p.add_subparsers(dest='bag_command', metavar='<play|record|info|summary>')

    pp = bsub.add_parser('play', help='publish a bag')
    pp.add_argument('bag', help='a .mcap file or a rosbag2 directory')
    pp.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    pp.add_argument('--topics', nargs='+', default=None, help='only these topics')
    pp.add_argument('--loop', action='store_true', help='start again at the end')
    pp.add_argument('--clock', action='store_true',
                    help='publish rosgraph_msgs/Clock on /clock (for use_sim_time)')
    pp.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                    help='publish a recorded topic under another name')
    pp.add_argument('--wait', type=float, default=2.0,
                    help='seconds to wait for a subscriber before starting (default 2)')
    pp.add_argument('--json', action='store_true', help='print a JSON summary at the end')
    pp.set_defaults(func=run_play)

    pr = bsub.add_parser('record', help='record topics into an MCAP bag')
    pr.add_argument('--topics', nargs='+', required=True, help='topics to record')
    pr.add_argument('--out', required=True, help='output: X.mcap (one file) or a directory')
    pr.add_argument('--duration', type=float, default=0.0,
                    help='stop after this many seconds (default: until Ctrl-C/SIGTERM)')
    pr.add_argument('--json', action='store_true', help='print a JSON summary at the end')
    pr.set_defaults(func=run_record)

    pi = bsub.add_parser('info', help='topics, types, counts and duration of a bag')
    pi.add_argument('bag')
    pi.add_argument('--json', action='store_true')
    pi.set_defaults(func=run_info)
    ps = bsub.add_parser('summary', help='summarise a recorded run of the node graph')
    ps.add_argument('bag', help='the outputs MCAP that scripts/replay.sh records')
    ps.add_argument('--json', action='store_true')
    ps.add_argument('--out', default=None, help='also write the JSON summary here')
    ps.set_defaults(func=run_summary)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    return p


def _parse_remap(items):
    out = {}
    for it in items:
        if ':=' not in it:
            raise ValueError(f'--remap expects FROM:=TO, got {it!r}')
        a, b = it.split(':=', 1)
        out[a] = b
    return out


def _install_stop(stop):
    import signal
    signal.signal(signal.SIGINT, lambda *_: stop())
    signal.signal(signal.SIGTERM, lambda *_: stop())


def run_play(args):
    import json
    import time

    import rclpy

    from ..ros.bag import BagPlayer, bag_info
    bag_info(args.bag)  # bad path or bag: a clear error before ROS starts
    rclpy.init(args=['--ros-args', '-p', 'use_sim_time:=false'])
    node = rclpy.create_node('semsafe_bag_player')
    try:
        player = BagPlayer(node, args.bag, rate=args.rate, topics=args.topics, loop=args.loop,
                           clock=args.clock, remap=_parse_remap(args.remap))
        _install_stop(player.stop)
        player.wait_for_subscribers(args.wait)
        stats = player.play()
        time.sleep(0.3)  # let the last reliable samples go out before the participant leaves
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if args.json:
        print(json.dumps({'bag': args.bag, 'published': stats.published, 'loops': stats.loops,
                          'wall_s': round(stats.wall_s, 3), 'per_topic': stats.per_topic}))
    else:
        print(f'played {stats.published} messages from {args.bag} in {stats.wall_s:.1f} s')
    return 0


def run_record(args):
    import json
    import threading
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ..ros.bag import BagRecorder
    rclpy.init(args=['--ros-args'])
    node = rclpy.create_node('semsafe_bag_recorder')
    done = threading.Event()
    _install_stop(done.set)
    rec = None
    try:
        rec = BagRecorder(node, args.out, args.topics)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        t0 = time.monotonic()
        while not done.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.05)
            if args.duration > 0 and time.monotonic() - t0 >= args.duration:
                break
    finally:
        out = rec.close() if rec is not None else None
        node.destroy_node()
        rclpy.try_shutdown()
    if args.json:
        print(json.dumps({'out': str(out), 'counts': rec.counts, 'missing': rec.pending}))
    else:
        print(f'recorded {sum(rec.counts.values())} messages on {len(rec.counts)} topics to {out}'
              + (f'; never seen: {rec.pending}' if rec.pending else ''))
    return 0


def run_info(args):
    import json

    from ..ros.bag import bag_info
    info = bag_info(args.bag)
    if args.json:
        print(json.dumps({'path': info.path, 'duration_s': info.duration_s,
                          'messages': info.messages,
                          'topics': {t: {'type': i.msgtype, 'count': i.count,
                                         'latched': i.latched}
                                     for t, i in info.topics.items()}}))
        return 0
    print(f'{info.path}: {info.messages} messages, {info.duration_s:.2f} s')
    for t, i in sorted(info.topics.items()):
        print(f'  {t:<32} {i.msgtype:<40} {i.count:>6}' + ('  latched' if i.latched else ''))
    return 0



def run_summary(args):
    import json

    from ..ros.summary import format_summary, summarize
    s = summarize(args.bag)
    if args.out:
        with open(args.out, 'w') as f:
            json.dump(s, f, indent=2)
    print(json.dumps(s) if args.json else format_summary(s))
    return 0
