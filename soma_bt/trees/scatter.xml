<?xml version="1.0"?>
<root BTCPP_format="4">
  <Include file="perceive.xml"/>

  <!-- One scatter strike planned in the virtual world, then a new look at the table.
       Nothing to do when every piece is already isolated. -->
  <BehaviorTree ID="ScatterOnce" frame="{frame}" scene="{scene}" picked="{picked}"
                scatter_plan="{scatter_plan}">
    <Fallback name="ScatterOnce">
      <AllIsolated name="NothingToScatter" scene="{scene}" picked="{picked}"/>
      <Sequence name="Scatter">
        <PlanScatter scene="{scene}" scatter_plan="{scatter_plan}"/>
        <ExecuteScatter scatter_plan="{scatter_plan}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterScatter" frame="{frame}" scene="{scene}"/>
      </Sequence>
    </Fallback>
  </BehaviorTree>
</root>
