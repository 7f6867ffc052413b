<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="hybrid">
  <Include file="perceive.xml"/>
  <Include file="scatter.xml"/>
  <Include file="singulate.xml"/>

  <!-- The paper's hybrid flow: perceive, scatter once, then pick isolated pieces and push
       clusters apart until every piece is picked and a last look sees the table clear; home. -->
  <BehaviorTree ID="hybrid">
    <Sequence name="hybrid">
      <SubTree ID="PerceiveScene" name="PerceiveFirst" frame="{frame}" scene="{scene}"/>
      <Fallback name="ScatterOrLookAgain">
        <SubTree ID="ScatterOnce" name="ScatterOnce" frame="{frame}" scene="{scene}"
                 picked="{picked}" scatter_plan="{scatter_plan}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterFailedScatter" frame="{frame}"
                 scene="{scene}"/>
      </Fallback>
      <SubTree ID="Singulate" name="Singulate" frame="{frame}" scene="{scene}"
               picked="{picked}" push_plan="{push_plan}"/>
      <MoveHome/>
    </Sequence>
  </BehaviorTree>
</root>
