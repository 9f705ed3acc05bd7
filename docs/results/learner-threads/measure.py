#!/usr/bin/env python3
"""Each shipped topology with the shipped learner (1 thread, pinned) and with 2 learner threads
(unpinned) while the actors and the replay server run at nice 10; interleaved A, B per topology.
  python3 docs/results/learner-threads/measure.py [REPS] [TOPOLOGY…]   (after cargo build --release)
Writes target/learner-threads/{rows.json, runs/}; one JSON line per run on stdout."""
import json, re, subprocess, sys, time, pathlib
root = pathlib.Path(__file__).resolve().parents[3]
out = root / 'target/learner-threads'
cases = [  # (name, file, env_steps)
    ('local-2core', 'deploy/topologies/local-2core.toml', 20000),
    ('quadrotor-notebook', 'deploy/topologies/quadrotor-notebook.toml', 6000),
    ('intersection-double-dqn', 'deploy/topologies/intersection-double-dqn.toml', 6000),
    ('intersection-best', 'deploy/experiments/intersection-best.toml', 24000),
    ('halfcheetah-td3-cleanrl', 'deploy/experiments/halfcheetah-td3-cleanrl.toml', 40000),
]
reps = int(sys.argv[1]) if len(sys.argv) > 1 else 1
if len(sys.argv) > 2:
    cases = [c for c in cases if c[0] in sys.argv[2:]]
out.mkdir(parents=True, exist_ok=True)
def variant(text, two):
    """The topology with one learner thread pinned to core 1, or two threads unpinned."""
    sec = None; lines = []
    for line in text.splitlines():
        m = re.match(r'^\[(.+)\]\s*$', line)
        if m: sec = m.group(1)
        if sec == 'learner' and re.match(r'^\s*(cpu|threads)\s*=', line):
            continue
        lines.append(line)
        if m and sec == 'learner':
            lines.append('threads = 2' if two else 'threads = 1\ncpu = 1')
    return '\n'.join(lines) + '\n'
rows = []
for rep in range(reps):
    for name, f, steps in cases:
        for two in (False, True):
            text = variant((root / f).read_text(), two)
            tag = f'{name}-{"t2nice" if two else "t1"}-r{rep}'
            topo = out / f'{tag}.toml'; topo.write_text(text)
            sets = ['--set', f'run.env_steps={steps}', '--set', 'run.final_eval_episodes=5']
            nice = 10 if two else 0
            sets += ['--set', f'actors.nice={nice}', '--set', f'replay.nice={nice}']
            t0 = time.time()
            r = subprocess.run([str(root / 'target/release/shmrl'), 'run', str(topo), '--runs-dir', str(out / 'runs'),
                                '--run-id', tag, '--quiet', '--no-plots'] + sets, capture_output=True, text=True, cwd=root)
            if r.returncode != 0:
                print(tag, 'FAILED', r.stderr[-2000:], flush=True); continue
            s = json.load(open(out / 'runs' / tag / 'summary.json'))
            row = dict(tag=tag, updates=s['learner_updates'], ups=s['learner_updates_per_second'],
                       env_steps=s['env_steps'], train_s=s['train_seconds'],
                       env_per_s=s['env_steps'] / s['train_seconds'], wall=time.time() - t0,
                       loop=s.get('learner_loop_seconds'))
            lp = row['loop'] or {}
            busy = sum(v for k, v in lp.items() if k != 'waiting' and isinstance(v, (int, float)))
            row['ups_busy'] = row['updates'] / busy if busy else None
            rows.append(row); print(json.dumps(row), flush=True)
json.dump(rows, open(out / 'rows.json', 'w'), indent=1)
