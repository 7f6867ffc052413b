<?xml version="1.0"?>
<root BTCPP_format="4" main_tree_to_execute="pure_push">
  <Include file="perceive.xml"/>
  <Include file="singulate.xml"/>

  <!-- Pushing only: perceive, then pick isolated pieces and push clusters apart until every
       piece is picked and a last look sees the table clear; home. -->
  <BehaviorTree ID="pure_push">
    <Sequence name="pure_push">
      <SubTree ID="PerceiveScene" name="PerceiveFirst" frame="{frame}" scene="{scene}"/>
      <SubTree ID="Singulate" name="Singulate" frame="{frame}" scene="{scene}"
               picked="{picked}" push_plan="{push_plan}"/>
      <MoveHome/>
    </Sequence>
  </BehaviorTree>
</root>
