<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="scatter_once">
  <Include file="perceive.xml"/>

  <!-- One strike and a look: SUCCESS when every piece is then isolated and none has gone
       missing from view (off the table). Picks nothing. The strike is planned as the shared
       ScatterOnce subtree plans it (scatter.xml), but singulate_first: this tree fails on a
       cluster as on a lost piece, so a strike that singulates in the virtual world outranks
       a safe one predicted to leave a cluster (hybrid pushes a cluster, and strikes safe). -->
  <BehaviorTree ID="scatter_once">
    <Sequence name="scatter_once">
      <SubTree ID="PerceiveScene" name="PerceiveFirst" frame="{frame}" scene="{scene}"/>
      <Fallback name="ScatterOnce">
        <AllIsolated name="NothingToScatter" scene="{scene}" picked="{picked}"/>
        <Sequence name="Scatter">
          <PlanScatter scene="{scene}" scatter_plan="{scatter_plan}" singulate_first="true"/>
          <ExecuteScatter scatter_plan="{scatter_plan}"/>
          <SubTree ID="PerceiveScene" name="PerceiveAfterScatter" frame="{frame}"
                   scene="{scene}"/>
        </Sequence>
      </Fallback>
      <NoneMissing name="NoneLost" picked="{picked}" looks="1"/>
      <AllIsolated name="AllIsolated" scene="{scene}" picked="{picked}"/>
    </Sequence>
  </BehaviorTree>
</root>
