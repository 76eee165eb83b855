"""The closed-loop demo end to end: sim_robot + the whole graph over DDS (scripts/demo.sh)."""
import json
import os
import pathlib
import subprocess

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

pytest.importorskip('rclpy')

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize('perception', ['on', 'off'])   # on: README command 1 as it is
def test_demo_closed_loop(tmp_path, perception):
    out = tmp_path / 'demo'
    r = subprocess.run([str(REPO / 'scripts' / 'demo.sh'), '--out', str(out),
                        '--perception', perception, '--timeout', '150'],
                       env=dict(os.environ), capture_output=True, text=True, timeout=200)
    assert r.returncode in (0, 3, 4), r.stdout + r.stderr
    s = json.loads((out / 'summary.json').read_text())
    logs = f"\n{r.stdout}\nlogs: {s['logs']}"
    assert s['collision_steps'] == 0 and s['min_clearance_m'] > 0, logs
    assert s['reached_goal'], f'the car did not reach the goal{logs}'
    assert r.returncode == 0
    assert s['barrier_states'] > 50 and s['commands'] > 50, logs
    assert s['min_h_s'] is not None and s['qp_solved'] > 0, logs
    # the car holds still (stop commands only) until the first barrier state
    assert s['moved_before_first_barrier_m'] < 1e-3, logs
    assert s['max_speed_cmd_before_first_barrier'] == 0.0, logs
    assert s['path_length_m'] > 0.5, f'the car did not move{logs}'
    for f in ('run.mcap', 'trajectory.png', 'summary.txt'):
        assert (out / f).stat().st_size > 0
    # the recorded MCAP holds the closed loop
    from semsafe_ros.ros.bag import bag_info
    topics = bag_info(out / 'run.mcap').topics
    assert {'/odom', '/drive', '/barrier_state', '/sim/clearance'} <= set(topics)
