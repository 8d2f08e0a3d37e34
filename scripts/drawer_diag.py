# Where a Drawer policy goes: from the trace of an evaluation run with FPV_EVAL_TRACE=1, for each
# episode the point where the policy first commanded the gripper closed, the handle nearest to it
# (the task's, the other drawer's, or none within 15 cm) and the hand's closest approach to the
# task's handle, beside the episode's success; then the counts. Python 3, standard library only.
#
#   FPV_EVAL_TRACE=1 fpv eval --run RUN --tasks OpenDrawer --episodes 50 --out OUT 2> OUT.trace
#   python3 scripts/drawer_diag.py OUT.trace OUT/results.json
import re, sys, json, collections
tr, res = sys.argv[1], sys.argv[2]
drawers = collections.defaultdict(dict); first_close = {}; closest = collections.defaultdict(lambda: 9.0)
pd = re.compile(r"(\w+) seed (\d+) drawer (\d) (\w+)( \(the task's\))?: handle \(([-\d.]+),([-\d.]+),([-\d.]+)\) \| (.*)")
ps = re.compile(r"(\w+) seed (\d+) t=\s*(\d+) chunk\[\d\] stage \d/\d hand \(([-\d.]+),([-\d.]+),([-\d.]+)\) policy \[([^\]]*)\]")
for line in open(tr):
    m = pd.match(line)
    if m:
        drawers[int(m[2])][int(m[3])] = (m[4], bool(m[5]), tuple(float(m[i]) for i in (6, 7, 8)), m[9]); continue
    m = ps.match(line)
    if m:
        seed = int(m[2]); hand = tuple(float(m[i]) for i in (4, 5, 6)); grip = float(m[7].split(',')[6])
        task = [d for d in drawers[seed].values() if d[1]][0][2]
        dist = sum((a - b) ** 2 for a, b in zip(hand, task)) ** 0.5
        closest[seed] = min(closest[seed], dist)
        if grip > 0 and seed not in first_close:
            first_close[seed] = (int(m[3]), hand)
r = json.load(open(res)); ok = {e['seed']: e['success'] for t in r['results'] for e in t['details']}
cats = collections.Counter()
for seed in sorted(drawers):
    ds = drawers[seed]; task = [d for d in ds.values() if d[1]][0]
    fc = first_close.get(seed)
    if fc is None:
        cat = 'never closed'; info = ''
    else:
        near = min(ds.values(), key=lambda d: sum((a - b) ** 2 for a, b in zip(fc[1], d[2])))
        dn = sum((a - b) ** 2 for a, b in zip(fc[1], near[2])) ** 0.5
        dt = sum((a - b) ** 2 for a, b in zip(fc[1], task[2])) ** 0.5
        cat = ('at the task handle' if dt < 0.05 else 'near the task handle (5-15 cm)' if dt < 0.15 else
               'at the other handle' if not near[1] and dn < 0.15 else 'at no handle (>15 cm from both)')
        info = f"t={fc[0]} hand x={fc[1][0]:+.2f} task x={task[2][0]:+.2f} d_task={dt:.2f}"
    cats[(cat, ok.get(seed))] += 1
    xs = ' '.join(f"{d[0]}{'*' if d[1] else ''}:{d[2][0]:+.2f}" for d in ds.values())
    print(f"{seed} {'OK  ' if ok.get(seed) else 'FAIL'} {task[3]:24s} [{xs}] closest {closest[seed]:.2f} | {cat} {info}")
print()
for (cat, s), n in sorted(cats.items(), key=lambda x: (str(x[0][0]), str(x[0][1]))):
    print(f"{n:3d} {'success' if s else 'failure'}: first close {cat}")
# Success by where the asked-for drawer stands (side as the instruction names it, handle x).
layout = collections.defaultdict(lambda: [0, 0])
for seed, ds in drawers.items():
    task = [d for d in ds.values() if d[1]][0]
    key = (task[0], f"{task[2][0]:+.2f}")
    layout[key][0] += bool(ok.get(seed)); layout[key][1] += 1
print()
for (side, x), (k, n) in sorted(layout.items()):
    print(f"{k:3d}/{n:<3d} the task's drawer: {side} at x = {x}")
