import subprocess, sumolib
NET='merge.net.xml'
open('m.nod.xml','w').write('''<nodes>
 <node id="n0" x="0" y="0"/>
 <node id="r0" x="100" y="-6.4"/>
 <node id="n1" x="200" y="0"/>
 <node id="n2" x="300" y="0"/>
 <node id="n3" x="320" y="0"/>
</nodes>''')
open('m.edg.xml','w').write('''<edges>
 <edge id="main" from="n0" to="n1" numLanes="2" speed="32" spreadType="right"/>
 <edge id="ramp" from="r0" to="n1" numLanes="1" speed="32" spreadType="right" length="100"/>
 <edge id="merge" from="n1" to="n2" numLanes="3" speed="32" spreadType="right">
   <lane index="0" acceleration="true"/>
 </edge>
 <edge id="out" from="n2" to="n3" numLanes="2" speed="32" spreadType="right"/>
</edges>''')
open('m.con.xml','w').write('''<connections>
 <connection from="main" to="merge" fromLane="0" toLane="1"/>
 <connection from="main" to="merge" fromLane="1" toLane="2"/>
 <connection from="ramp" to="merge" fromLane="0" toLane="0"/>
 <connection from="merge" to="out" fromLane="1" toLane="0"/>
 <connection from="merge" to="out" fromLane="2" toLane="1"/>
</connections>''')
subprocess.check_call([sumolib.checkBinary('netconvert'),'-n','m.nod.xml','-e','m.edg.xml','-x','m.con.xml',
  '--no-internal-links','--junctions.limit-turn-speed','-1','--offset.disable-normalization','--no-turnarounds','-o',NET])
net=sumolib.net.readNet(NET)
for e in net.getEdges():
    for l in e.getLanes():
        print(l.getID(), round(l.getLength(),2), l.getSpeed(), [tuple(round(c,2) for c in p) for p in l.getShape()], [c.getToLane().getID() for c in l.getOutgoing()])
