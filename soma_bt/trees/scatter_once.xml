<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="scatter_once">
  <Include file="perceive.xml"/>
  <Include file="scatter.xml"/>

  <!-- One strike and a look: SUCCESS when every piece is then isolated. Picks nothing. -->
  <BehaviorTree ID="scatter_once">
    <Sequence name="scatter_once">
      <SubTree ID="PerceiveScene" name="PerceiveFirst" frame="{frame}" scene="{scene}"/>
      <SubTree ID="ScatterOnce" name="ScatterOnce" frame="{frame}" scene="{scene}"
               picked="{picked}" scatter_plan="{scatter_plan}"/>
      <AllIsolated name="AllIsolated" scene="{scene}" picked="{picked}"/>
    </Sequence>
  </BehaviorTree>
</root>
