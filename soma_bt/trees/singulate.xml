<?xml version="1.0"?>
<root BTCPP_format="4">
  <Include file="perceive.xml"/>

  <!-- Pick the isolated pieces, nearest the gripper first, from the current scene, until none
       is left or a pick fails. A pick that fails is tried again after the next look, up to
       max_attempts times per piece; FAILURE once a piece has used them all up (it is given
       up: the task cannot succeed). -->
  <BehaviorTree ID="PickAllIsolated" scene="{scene}" picked="{picked}">
    <Sequence name="PickAllIsolated">
      <ForceSuccess name="PickWhileAnyIsolated">
        <KeepRunningUntilFailure name="EachIsolated">
          <Sequence name="PickOne">
            <AnyIsolated scene="{scene}" picked="{picked}"/>
            <PickNearestIsolated scene="{scene}" picked="{picked}" max_attempts="3"/>
          </Sequence>
        </KeepRunningUntilFailure>
      </ForceSuccess>
      <NoneGivenUp name="NoPieceGivenUp"/>
    </Sequence>
  </BehaviorTree>

  <!-- Before picking: a piece standing on cube edges or leaning (vision: its pose explains too
       little of what the camera sees) may have a pose, and so a grasp, a cube off, and fingers
       closing there shove it. Unless it has room for that (the clearance plus a cube to every
       other piece), it is pushed away from the others and looked at again, each piece at most
       max_pushes times; then it is picked as it lies. Always SUCCESS. -->
  <BehaviorTree ID="RoomForTilted" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <ForceSuccess name="PushWhileAnyTiltedCrowded">
      <KeepRunningUntilFailure name="EachTilted">
        <Sequence name="PushTilted">
          <AnyTilted scene="{scene}" picked="{picked}"/>
          <PlanTiltedPush scene="{scene}" picked="{picked}" push_plan="{push_plan}"
                          max_pushes="2"/>
          <ExecutePush push_plan="{push_plan}"/>
          <SubTree ID="PerceiveScene" name="PerceiveAfterTiltedPush" frame="{frame}"
                   scene="{scene}"/>
        </Sequence>
      </KeepRunningUntilFailure>
    </ForceSuccess>
  </BehaviorTree>

  <!-- Before picking: a piece resting on something the camera does not see (vision: a cube
       of it is held up by nothing seen) hides a piece it touches, so it is not isolated. It is
       pushed off, the pads passing over what it rests on, and looked at again, each piece at
       most max_pushes times; then it is picked as it lies. Always SUCCESS. -->
  <BehaviorTree ID="OffUnseen" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <ForceSuccess name="PushWhileAnyOnUnseen">
      <KeepRunningUntilFailure name="EachOnUnseen">
        <Sequence name="PushOffUnseen">
          <AnyOnUnseen scene="{scene}" picked="{picked}"/>
          <PlanPushOffUnseen scene="{scene}" picked="{picked}" push_plan="{push_plan}"
                             max_pushes="2"/>
          <ExecutePush push_plan="{push_plan}"/>
          <SubTree ID="PerceiveScene" name="PerceiveAfterPushOffUnseen" frame="{frame}"
                   scene="{scene}"/>
        </Sequence>
      </KeepRunningUntilFailure>
    </ForceSuccess>
  </BehaviorTree>

  <!-- Before picking: while a piece seen before is missing from the last look, it may lie
       hidden where the camera sees nothing (under an overhang, in a tall stack's shadow), and a
       piece seen beside such a spot may not be isolated from it. Such a piece is pushed away
       from those spots and looked at again, each piece at most max_pushes times; then it is
       picked as it lies. One that no push can slide away waits for the next cluster push
       (it may uncover the hidden piece) before it is picked. Always SUCCESS. -->
  <BehaviorTree ID="AwayFromHidden" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <ForceSuccess name="PushWhileAnyByHidden">
      <KeepRunningUntilFailure name="EachByHidden">
        <Sequence name="PushFromHidden">
          <AnyByHidden scene="{scene}" picked="{picked}"/>
          <PlanPushFromHidden scene="{scene}" picked="{picked}" push_plan="{push_plan}"
                              max_pushes="2"/>
          <ExecutePush push_plan="{push_plan}"/>
          <SubTree ID="PerceiveScene" name="PerceiveAfterPushFromHidden" frame="{frame}"
                   scene="{scene}"/>
        </Sequence>
      </KeepRunningUntilFailure>
    </ForceSuccess>
  </BehaviorTree>

  <!-- Unless every piece is picked: push the cluster nearest the gripper along the PCA axis
       of its contact and look again; or, when a piece is still isolated (its pick failed, or
       waited for this push), just look again; or, when a piece is out of view and one has been picked since the last
       look (it may have lain on the other), look again; or, when no push was found in a look
       from before a pick (the grasp may have moved what it left), look again; or, when the
       virtual world could predict no push (its settled pieces lie under every start), take
       the push the kinematic model ranks best, or when no push line has a free start at all
       (pieces leaning on each other), give a tilted piece of the cluster room, and look again.
       FAILURE when none of these applies. -->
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
        <AnyIsolated scene="{scene}" picked="{picked}" waiting="true"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterFailedPick" frame="{frame}"
                 scene="{scene}"/>
      </Sequence>
      <Sequence name="LookUnderPicked">
        <AnyUncovered scene="{scene}" picked="{picked}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterUncovering" frame="{frame}"
                 scene="{scene}"/>
      </Sequence>
      <Sequence name="LookAfterPicks">
        <PickedSinceLook/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterPicks" frame="{frame}" scene="{scene}"/>
      </Sequence>
      <Sequence name="PushUnpredicted">
        <AnyCluster scene="{scene}" picked="{picked}"/>
        <PlanPush name="PlanUnpredictedPush" scene="{scene}" picked="{picked}"
                  push_plan="{push_plan}" unpredicted="true"/>
        <ExecutePush push_plan="{push_plan}"/>
        <SubTree ID="PerceiveScene" name="PerceiveAfterUnpredictedPush" frame="{frame}"
                 scene="{scene}"/>
      </Sequence>
    </Fallback>
  </BehaviorTree>

  <!-- Rounds of picking and pushing until every piece has been picked (paper, Figure 2); a piece
       resting on an unseen one is pushed off it, one beside where a missing piece may hide
       pushed away, and a tilted piece given room, before the picks of a round.
       Once every piece seems picked, one last look at the table: a grasp that slipped without
       the gripper noticing leaves its piece in view, that piece counts as not picked, and the
       rounds go on to pick it again. Done only when every piece is picked and that last look
       saw the table clear.
       A piece that has gone missing from view (knocked off the table), or whose pick attempts
       all failed, ends the rounds; the final check then fails the tree. -->
  <BehaviorTree ID="Singulate" frame="{frame}" scene="{scene}" picked="{picked}"
                push_plan="{push_plan}">
    <Fallback name="Singulate">
      <KeepRunningUntilFailure name="Rounds">
        <Sequence name="Round">
          <Inverter name="NotAllPicked">
            <AllPicked scene="{scene}" picked="{picked}"/>
          </Inverter>
          <NoneMissing name="NoneLost" picked="{picked}"/>
          <SubTree ID="OffUnseen" name="OffUnseen" frame="{frame}" scene="{scene}"
                   picked="{picked}" push_plan="{push_plan}"/>
          <SubTree ID="AwayFromHidden" name="AwayFromHidden" frame="{frame}" scene="{scene}"
                   picked="{picked}" push_plan="{push_plan}"/>
          <SubTree ID="RoomForTilted" name="RoomForTilted" frame="{frame}" scene="{scene}"
                   picked="{picked}" push_plan="{push_plan}"/>
          <SubTree ID="PickAllIsolated" name="PickIsolated" scene="{scene}" picked="{picked}"/>
          <Fallback name="LastLookOrPush">
            <Sequence name="LastLook">
              <AllPicked name="AllPickedNow" scene="{scene}" picked="{picked}"/>
              <SubTree ID="PerceiveScene" name="PerceiveLast" frame="{frame}" scene="{scene}"/>
            </Sequence>
            <SubTree ID="PushNearestCluster" name="PushCluster" frame="{frame}" scene="{scene}"
                     picked="{picked}" push_plan="{push_plan}"/>
          </Fallback>
        </Sequence>
      </KeepRunningUntilFailure>
      <Sequence name="Done">
        <AllPicked name="AllPicked" scene="{scene}" picked="{picked}" report="true"/>
        <TableClear name="TableClear" scene="{scene}" picked="{picked}" report="true"/>
      </Sequence>
    </Fallback>
  </BehaviorTree>
</root>
