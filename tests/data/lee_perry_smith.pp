<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name="LeePerrySmith.obj"/>
  <templateName name=""/>
 </DocumentData>
 <point x="-0.97830" y="1.60434" z="1.72004" name="eye_outer_r" active="1"/>
 <point x="-0.42404" y="1.62437" z="1.84799" name="eye_inner_r" active="1"/>
 <point x="0.11018" y="1.63773" z="1.88067" name="eye_inner_l" active="1"/>
 <point x="0.75793" y="1.60434" z="1.73218" name="eye_outer_l" active="1"/>
 <point x="-0.45075" y="0.39566" z="2.06918" name="mouth_corner_r" active="1"/>
 <point x="0.35726" y="0.35559" z="2.06524" name="mouth_corner_l" active="1"/>
 <point x="-0.01669" y="1.05008" z="2.54919" name="nose_tip" active="1"/>
 <point x="-0.01669" y="0.79633" z="2.30123" name="subnasale" active="1"/>
 <point x="-0.01002" y="0.58264" z="2.33604" name="lip_upper_mid" active="1"/>
 <point x="-0.01002" y="0.30217" z="2.29007" name="lip_lower_mid" active="1"/>
 <point x="-0.01669" y="-0.63940" z="1.72820" name="chin" active="1"/>
 <point x="-0.01669" y="1.66444" z="2.17825" name="nasion" active="1"/>
</PickedPoints>
