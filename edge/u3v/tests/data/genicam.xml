<?xml version="1.0" encoding="utf-8"?>
<RegisterDescription ModelName="SF-VIS" VendorName="specfuse" ToolTip="Emulated VIS camera"
    StandardNameSpace="None" SchemaMajorVersion="1" SchemaMinorVersion="1" SchemaSubMinorVersion="0"
    MajorVersion="1" MinorVersion="0" SubMinorVersion="0" ProductGuid="00000000-0000-0000-0000-000000000001"
    VersionGuid="00000000-0000-0000-0000-000000000002"
    xmlns="http://www.genicam.org/GenApi/Version_1_1">
  <Category Name="Root" NameSpace="Standard">
    <pFeature>Width</pFeature>
    <pFeature>Height</pFeature>
    <pFeature>PixelFormat</pFeature>
  </Category>
  <Integer Name="Width" NameSpace="Standard"><Value>2048</Value></Integer>
  <Integer Name="Height" NameSpace="Standard"><Value>1088</Value></Integer>
  <Enumeration Name="PixelFormat" NameSpace="Standard">
    <EnumEntry Name="Mono10p"><Value>17432646</Value></EnumEntry>
    <Value>17432646</Value>
  </Enumeration>
</RegisterDescription>
