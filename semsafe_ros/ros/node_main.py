"""Shared entry-point plumbing: init, spin, and a clean shutdown on Ctrl-C or SIGTERM."""
from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading

import rclpy
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.signals import SignalHandlerOptions


# How often the spin loop looks at the stop flag a signal handler set [s]: the longest a
# Ctrl-C or SIGTERM waits before the node starts its shutdown.
STOP_POLL_S = 0.1


# Parameters rclpy declares on every node itself: not this package's to document.
RCLPY_PARAMETERS = ('use_sim_time', 'start_type_description_service')


def parameter_help(node_cls) -> str:
    """What ``NODE --help`` prints: usage and every declared parameter with its default,
    range and description (a node with its defaults is built in a private context, not
    spun, and destroyed)."""
    from rcl_interfaces.msg import ParameterType
    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx)
    try:
        node = node_cls(context=ctx)
        try:
            names = sorted(n for n in node._parameters if n not in RCLPY_PARAMETERS)
            descs = node.describe_parameters(names)
            rows = []
            for name, d in zip(names, descs):
                value = node.get_parameter(name).value
                rng = ''
                if d.type == ParameterType.PARAMETER_DOUBLE and d.floating_point_range:
                    r = d.floating_point_range[0]
                    rng = f'[{r.from_value:g}, {r.to_value:g}]'
                elif d.type == ParameterType.PARAMETER_INTEGER and d.integer_range:
                    r = d.integer_range[0]
                    rng = f'[{r.from_value}, {r.to_value}]'
                rows.append((name, repr(value) if isinstance(value, str) else str(value), rng,
                             d.description))
        finally:
            stop_workers = getattr(node, 'stop_workers', None)
            if stop_workers is not None:
                stop_workers()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    exe = getattr(node_cls, 'executable', getattr(node_cls, 'node_name', node_cls.__name__))
    doc = (sys.modules[node_cls.__module__].__doc__ or '').strip().split('\n\n')[0]
    w = max((len(r[0]) for r in rows), default=0)
    v = min(max((len(r[1]) for r in rows), default=0), 24)
    g = max((len(r[2]) for r in rows), default=0)
    lines = [f'usage: {exe} [--ros-args [-p NAME:=VALUE ...] [--params-file FILE]]', '',
             doc, '', 'parameters (read at start-up; default, range, what it is):']
    lines += [f'  {n:<{w}}  {val:<{v}}  {rng:<{g}}  {desc}' for n, val, rng, desc in rows]
    return '\n'.join(lines)


def run_node(node_cls, args=None) -> int:
    """Create ``node_cls()``, spin until shutdown, and always destroy it cleanly."""
    argv = list(args if args is not None else sys.argv)
    if '-h' in argv[1:] or '--help' in argv[1:]:   # before or after --ros-args
        print(parameter_help(node_cls))
        sys.stdout.flush()
        os._exit(0)   # no interpreter finalisation: see the end of this function
    # A crash in a C extension (DDS, torch, open3d) prints every thread's Python stack to the
    # node's log instead of dying silently with status -11.
    faulthandler.enable()
    stop = threading.Event()

    def request_stop(signum, _frame):
        if stop.is_set():  # a second Ctrl-C or SIGTERM: the teardown hangs, leave now
            os._exit(128 + signum)
        stop.set()

    # rclpy's own handlers shut the context down from a signal thread while this thread may be
    # logging or destroying publishers: that race crashed nodes with SIGSEGV at Ctrl-C (2 of 25
    # smoke runs). Here a signal only sets a flag; the one thread tears everything down in order.
    name = getattr(node_cls, 'node_name', node_cls.__name__)
    try:
        rclpy.init(args=args if args is not None else sys.argv,
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as e:   # rcl's RCLError: a params file that is missing or not YAML, ...
        hint = (' (a --params-file path is relative to the working directory)'
                if '--params-file' in argv else '')
        print(f'{name}: error: {e}{hint}', file=sys.stderr)
        return 1
    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)  # kill, bringup scripts: the same clean stop
    node = None
    executor = None
    rc = 0
    try:
        node = node_cls()
        # Nodes that decode big maps beside a fast loop ask for threads (callback groups).
        threads = int(getattr(node, 'executor_threads', 1))
        executor = (MultiThreadedExecutor(num_threads=threads) if threads > 1
                    else SingleThreadedExecutor())
        executor.add_node(node)
        while not stop.is_set() and node.context.ok():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:  # bad parameters or files at start-up: one clear line, exit 1
        from rclpy.exceptions import InvalidParameterValueException
        if not rclpy.ok():
            # Ctrl-C or SIGTERM tore the context down under the constructor or a callback
            # (a publisher or timer made on, or used through, a dead context raises): that
            # is the stop that was asked for, not a failure of the node.
            print(f'{getattr(node_cls, "node_name", node_cls.__name__)}: stopped during '
                  f'{"start-up" if node is None else "a callback"} ({type(e).__name__}: {e})',
                  file=sys.stderr)
        elif not isinstance(e, (ValueError, FileNotFoundError, InvalidParameterValueException)):
            if not isinstance(executor, MultiThreadedExecutor):
                raise
            # the threaded exit below skips the interpreter's own report: print it here
            import traceback
            traceback.print_exc()
            rc = 1
        else:
            print(f'{getattr(node_cls, "node_name", node_cls.__name__)}: error: {e}',
                  file=sys.stderr)
            rc = 1
            rclpy.try_shutdown()
            return 1
    finally:
        threaded = isinstance(executor, MultiThreadedExecutor)
        # A node's own worker threads end first, while executor, node and context still exist.
        stop_workers = getattr(node, 'stop_workers', None)
        if stop_workers is not None:
            stop_workers()
        if executor is not None and not threaded:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            if node.context.ok():
                node.get_logger().info('shutting down')
            else:  # after Ctrl-C the context is gone and /rosout with it
                print(f'[{node.get_name()}] shutting down', file=sys.stderr)
            if threaded:
                # A worker thread may still be inside a callback (e.g. indexing a big map);
                # tearing the executor or the node down under it crashes the process now and
                # then (SIGSEGV, seen on SIGINT during a map update). The process is ending:
                # leave without the teardown (status 1 after an uncaught callback error).
                sys.stderr.flush()
                sys.stdout.flush()
                os._exit(rc)
            node.destroy_node()
        rclpy.try_shutdown()
    # Leave without interpreter finalisation: with DDS threads still winding down, C-extension
    # destructors (torch, open3d, rclpy) at exit crashed a node now and then (SIGSEGV after a
    # clean shutdown, seen in the 6-node smoke run). Everything is flushed and torn down above.
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(rc)
