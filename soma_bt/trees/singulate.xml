<?xml version="1.0"?>
<root BTCPP_format="4">
  <Include file="perceive.xml"/>

  <!-- Pick every isolated piece, nearest the gripper first, from the current scene. -->
  <BehaviorTree ID="PickAllIsolated" scene="{scene}" picked="{picked}">
    <ForceSuccess name="PickAllIsolated">
      <KeepRunningUntilFailure name="EachIsolated">
        <Sequence name="PickOne">
          <AnyIsolated scene="{scene}" picked="{picked}"/>
          <PickNearestIsolated scene="{scene}" picked="{picked}"/>
        </Sequence>
      </KeepRunningUntilFailure>
    </ForceSuccess>
  </BehaviorTree>

  <!-- Unless every piece is picked: push the cluster nearest the gripper along the PCA axis
       of its contact and look again; or, when a piece is still isolated (its pick failed),
       just look again. FAILURE when none of these applies. -->
  <BehaviorTree ID="PushNearestCluster" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <Fallback name="PushOrLook">
      <AllPicked name="NothingLeft" scene="{scene}" picked="{picked}"/>
      <Sequence name="Push">
        <AnyCluster scene="{scene}" picked="{picked}"/>
        <PlanPush scene="{scene}" picked="{picked}" push_plan="{push_plan}"/>
        <ExecutePush push_plan="{push_plan}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterPush" frame="{frame}" scene="{scene}"/>
      </Sequence>
      <Sequence name="LookAgain">
        <AnyIsolated scene="{scene}" picked="{picked}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterFailedPick" frame="{frame}"
                 scene="{scene}"/>
      </Sequence>
    </Fallback>
  </BehaviorTree>

  <!-- Rounds of picking and pushing until every piece has been picked (paper, Figure 2).
       A piece that has gone missing from view (knocked off the table) ends the rounds; the
       final check then fails the tree, naming each piece left and where it is. -->
  <BehaviorTree ID="Singulate" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <Fallback name="Singulate">
      <KeepRunningUntilFailure name="Rounds">
        <Sequence name="Round">
          <Inverter name="NotAllPicked">
            <AllPicked scene="{scene}" picked="{picked}"/>
          </Inverter>
          <NoneMissing name="NoneLost" picked="{picked}"/>
          <SubTree ID="PickAllIsolated" name="PickIsolated" scene="{scene}" picked="{picked}"/>
          <SubTree ID="PushNearestCluster" name="PushCluster" frame="{frame}" scene="{scene}"
                   picked="{picked}" push_plan="{push_plan}"/>
        </Sequence>
      </KeepRunningUntilFailure>
      <AllPicked name="Done" scene="{scene}" picked="{picked}" report="true"/>
    </Fallback>
  </BehaviorTree>
</root>
