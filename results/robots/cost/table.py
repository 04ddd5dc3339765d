import json,sys,collections
rows=[json.loads(l) for l in open(sys.argv[1])]
d={(r['round'],r['robot'],r['action'],r['binary']):r for r in rows}
key=sys.argv[2] if len(sys.argv)>2 else 'env_steps_per_s'
for a in ['absolute','pd_residual']:
  for robot in ['spatial-8cable','platform-ipanema2','platform-ipanema2-elastic']:
    for b in ['base','new']:
      vals=[];rat=[]
      for rd in (1,2,3):
        p=d[(rd,'paper-r3',a,b)][key]; x=d[(rd,robot,a,b)][key]
        vals.append(x); rat.append(x/p if p and x else float('nan'))
      print(f"{a:12s} {robot:26s} {b:4s} " + " ".join(f"{v:.3e}" if v else "-" for v in vals) + " | paper " + " ".join(f"{d[(rd,'paper-r3',a,b)][key]:.3e}" if d[(rd,'paper-r3',a,b)][key] else '-' for rd in (1,2,3)) + " | ratio " + " ".join(f"{x:.3f}" for x in rat))
  print()
print("new/base per round, same robot:")
for a in ['absolute','pd_residual']:
  for robot in ['paper-r3','spatial-8cable','platform-ipanema2','platform-ipanema2-elastic']:
    print(f"{a:12s} {robot:26s} "+" ".join(f"{d[(rd,robot,a,'new')][key]/d[(rd,robot,a,'base')][key]:.3f}" if d[(rd,robot,a,'base')][key] and d[(rd,robot,a,'new')][key] else '-' for rd in (1,2,3)))
