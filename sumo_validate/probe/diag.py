import libsumo as ts, sumolib, sys
seed=int(sys.argv[1]) if len(sys.argv)>1 else 1
ts.start([sumolib.checkBinary('sumo'),'-n','merge.net.xml','-r','rou_base.rou.xml','--step-length','0.1','--collision.action','remove','--collision.mingap-factor','0','--seed',str(seed),'--no-step-log','true','--no-warnings','true'])
OFF={'main':0,'ramp':100,'merge':200,'out':300}
for k in range(1200):
    ts.simulationStep(); t=ts.simulation.getTime()
    for vid in ts.simulation.getDepartedIDList():
        if t<40: print(f"t={t:.1f} dep {vid} lane={ts.vehicle.getLaneID(vid)} v={ts.vehicle.getSpeed(vid):.2f} lead={ts.vehicle.getLeader(vid,500)}")
    if k%100==99 and t<=120:
        rows=[]
        for vid in ts.vehicle.getIDList():
            l=ts.vehicle.getLaneID(vid); e=l.rsplit('_',1)[0]
            rows.append((l, round(OFF[e]+ts.vehicle.getLanePosition(vid)), round(ts.vehicle.getSpeed(vid),1)))
        rows.sort(key=lambda r:(r[0][-1] if not r[0].startswith('ramp') else 'r', r[1]))
        print('T',t, rows)
ts.close()
