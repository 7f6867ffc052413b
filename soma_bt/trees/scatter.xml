<?xml version="1.0"?>
<root BTCPP_format="4">
  <Include file="perceive.xml"/>

  <!-- One scatter strike planned in the virtual world, then a new look at the table.
       Nothing to do when every piece is already isolated. singulate_first (default false,
       for a tree that pushes what the strike leaves): "true" ranks a strike that singulates
       in the virtual world above a safe one predicted to leave a cluster (PlanScatter). -->
  <BehaviorTree ID="ScatterOnce" frame="{frame}" scene="{scene}" picked="{picked}"
                scatter_plan="{scatter_plan}" singulate_first="false">
    <Fallback name="ScatterOnce">
      <AllIsolated name="NothingToScatter" scene="{scene}" picked="{picked}"/>
      <Sequence name="Scatter">
        <PlanScatter scene="{scene}" scatter_plan="{scatter_plan}"
                     singulate_first="{singulate_first}"/>
        <ExecuteScatter scatter_plan="{scatter_plan}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterScatter" frame="{frame}" scene="{scene}"/>
      </Sequence>
    </Fallback>
  </BehaviorTree>
</root>
