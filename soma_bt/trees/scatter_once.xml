<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="scatter_once">
  <Include file="perceive.xml"/>
  <Include file="scatter.xml"/>

  <!-- One strike and a look: SUCCESS when every piece is then isolated, none has gone
       missing from view (off the table) and none lies outside the workspace (nothing brings
       it back: this tree picks nothing). Picks nothing. This tree fails on a cluster as on
       a lost piece, so its strike is planned singulate_first: a strike that singulates in
       the virtual world outranks a safe one predicted to leave a cluster (hybrid pushes a
       cluster, and strikes safe). -->
  <BehaviorTree ID="scatter_once">
    <Sequence name="scatter_once">
      <SubTree ID="PerceiveScene" name="PerceiveFirst" frame="{frame}" scene="{scene}"/>
      <SubTree ID="ScatterOnce" name="ScatterOnce" frame="{frame}" scene="{scene}"
               picked="{picked}" scatter_plan="{scatter_plan}" singulate_first="true"/>
      <NoneMissing name="NoneLost" picked="{picked}" looks="1" in_workspace="true"/>
      <AllIsolated name="AllIsolated" scene="{scene}" picked="{picked}"/>
    </Sequence>
  </BehaviorTree>
</root>
