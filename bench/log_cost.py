"""The cost of one log call: rclpy's logger against :class:`beatup_common.ros.fastlog.FastLogger`.

One node in this process (its own ROS domain, localhost only), its console output sent to
/dev/null; for ``--rounds`` rounds, ``--calls`` calls of each kind in turn (a 450-character
message, the size of the controller's re-design report): rclpy ``info``, FastLogger ``info``,
rclpy ``warning`` throttled to 60 s (so nothing after the first is written), FastLogger
``warning`` throttled the same. The median over the rounds of the mean time a call, and each
kind's ratio to rclpy ``info`` in the same run. Writes ``bench/results/log_cost.{md,json}``.

    .venv/bin/python bench/log_cost.py [--rounds 7] [--calls 200]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import time

from benchlib import REPO, machine, random_domain


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--rounds', type=int, default=7)
    parser.add_argument('--calls', type=int, default=200)
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' / 'log_cost')
    args = parser.parse_args(argv)
    os.environ['ROS_DOMAIN_ID'] = str(random_domain())
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.context import Context

    from beatup_common.ros.fastlog import FastLogger

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('log_cost', context=ctx)
    logger = node.get_logger()
    fast = FastLogger(logger)
    message = 'feedback re-designed: ' + 'x' * 428
    kinds = {
        'rclpy info': lambda: logger.info(message),
        'FastLogger info': lambda: fast.info(message),
        'rclpy warning, throttled': lambda: logger.warning(message, throttle_duration_sec=60.0),
        'FastLogger warning, throttled': lambda: fast.warning(message, 60.0),
    }
    times: dict[str, list[float]] = {k: [] for k in kinds}
    saved = os.dup(2)
    with open(os.devnull, 'w') as null:
        os.dup2(null.fileno(), 2)
        try:
            for r in range(args.rounds):
                for kind, call in kinds.items():
                    t0 = time.perf_counter()
                    for _ in range(args.calls):
                        call()
                    times[kind].append((time.perf_counter() - t0) / args.calls * 1e6)
                print(f'round {r + 1}/{args.rounds}', file=sys.stdout, flush=True)
        finally:
            os.dup2(saved, 2)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    med = {k: statistics.median(v) for k, v in times.items()}
    base = med['rclpy info']
    lines = [f'One log call, {args.rounds} rounds of {args.calls} calls of each kind in turn, '
             f'a {len(message)}-character message, the console to /dev/null.',
             f'Command: `.venv/bin/python bench/log_cost.py --rounds {args.rounds} '
             f'--calls {args.calls}`.', '',
             '| call | µs a call (median of rounds) | x rclpy info |', '|---|---|---|']
    lines += [f'| {k} | {v:.1f} | {v / base:.3f} |' for k, v in med.items()]
    text = '\n'.join(lines) + '\n'
    args.out.with_suffix('.md').write_text(text)
    args.out.with_suffix('.json').write_text(json.dumps(
        {'machine': machine(), 'rounds': args.rounds, 'calls': args.calls, 'us': times},
        indent=1) + '\n')
    print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
