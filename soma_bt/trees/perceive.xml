<?xml version="1.0"?>
<root BTCPP_format="4">
  <!-- Look at the table: move to the scan pose, take an RGB-D frame, perceive it. -->
  <BehaviorTree ID="PerceiveScene" frame="{frame}" scene="{scene}">
    <Sequence name="PerceiveScene">
      <Capture frame="{frame}"/>
      <Perceive frame="{frame}" scene="{scene}"/>
    </Sequence>
  </BehaviorTree>
</root>
