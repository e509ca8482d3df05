//! Bootstrap register maps: ABRM (technology-agnostic, at address 0), SBRM (U3V specific, at the address
//! in `ABRM.SBRM_Address`), SIRM (one per stream channel, at `SBRM.SIRM_Address`) and EIRM (event
//! interface, at `SBRM.EIRM_Address`). All registers little endian.
//!
//! Offsets and sizes: USB3 Vision 1.0 sec. 5.5 (ABRM, from GenCP), 5.6 (SBRM), 5.7 (SIRM) as reflected
//! in the AIA-contributed Wireshark dissector `packet-u3v.c` (offsets and the size each register is read
//! with), Aravis `src/arvuvcp.h` (offsets) and cameleon `device/src/u3v/register_map.rs` (offsets and
//! lengths). All three agree on every offset below.

use crate::Error;

/// One register: offset inside its map, size in bytes, and its name in the standard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Register {
    pub offset: u64,
    pub len: u16,
    pub name: &'static str,
}

const fn reg(offset: u64, len: u16, name: &'static str) -> Register {
    Register { offset, len, name }
}

/// Technology Agnostic Bootstrap Register Map (GenCP ABRM), at device address 0.
pub mod abrm {
    use super::{reg, Register};

    /// GenCP version the device complies with: major in bits 31..16, minor in 15..0 (RO).
    pub const GENCP_VERSION: Register = reg(0x0000, 4, "GenCP_Version");
    /// Manufacturer name, NUL-terminated string (RO).
    pub const MANUFACTURER_NAME: Register = reg(0x0004, 64, "Manufacturer_Name");
    /// Model name (RO).
    pub const MODEL_NAME: Register = reg(0x0044, 64, "Model_Name");
    /// Family name, valid if capability bit 8 (RO).
    pub const FAMILY_NAME: Register = reg(0x0084, 64, "Family_Name");
    /// Manufacturer-specific device version string (RO).
    pub const DEVICE_VERSION: Register = reg(0x00C4, 64, "Device_Version");
    /// Additional manufacturer information (RO).
    pub const MANUFACTURER_INFO: Register = reg(0x0104, 64, "Manufacturer_Info");
    /// Serial number string (RO): the identity the edge uses to find a camera again after an unplug.
    pub const SERIAL_NUMBER: Register = reg(0x0144, 64, "Serial_Number");
    /// User-defined name, writable if capability bit 0 (RW).
    pub const USER_DEFINED_NAME: Register = reg(0x0184, 64, "User_Defined_Name");
    /// Device capability bit field, see [`capability`](super::capability) (RO).
    pub const DEVICE_CAPABILITY: Register = reg(0x01C4, 8, "Device_Capability");
    /// Maximum time in ms the device takes to answer a command before it must send a PENDING_ACK (RO).
    pub const MAXIMUM_DEVICE_RESPONSE_TIME: Register = reg(0x01CC, 4, "Maximum_Device_Response_Time");
    /// Address of the manifest table (RO).
    pub const MANIFEST_TABLE_ADDRESS: Register = reg(0x01D0, 8, "Manifest_Table_Address");
    /// Address of the SBRM (RO).
    pub const SBRM_ADDRESS: Register = reg(0x01D8, 8, "SBRM_Address");
    /// Device configuration bit field (RW).
    pub const DEVICE_CONFIGURATION: Register = reg(0x01E0, 8, "Device_Configuration");
    /// Heartbeat timeout in ms; not used by U3V (RW).
    pub const HEARTBEAT_TIMEOUT: Register = reg(0x01E8, 4, "Heartbeat_Timeout");
    /// Message channel id; not used by U3V (RW).
    pub const MESSAGE_CHANNEL_ID: Register = reg(0x01EC, 4, "Message_Channel_channel_id");
    /// Current device time in ns, valid after a write to TIMESTAMP_LATCH (RO).
    pub const TIMESTAMP: Register = reg(0x01F0, 8, "Timestamp");
    /// Write 1 to latch the device clock into TIMESTAMP (WO).
    pub const TIMESTAMP_LATCH: Register = reg(0x01F8, 4, "Timestamp_Latch");
    /// Timestamp tick in ns (RO). 8 bytes per Wireshark and cameleon (Aravis gives only the offset).
    pub const TIMESTAMP_INCREMENT: Register = reg(0x01FC, 8, "Timestamp_Increment");
    /// Access privilege; not used by U3V (RW).
    pub const ACCESS_PRIVILEGE: Register = reg(0x0204, 4, "Access_Privilege");
    /// Endianness of protocol fields and bootstrap registers; U3V supports little endian only (RO).
    pub const PROTOCOL_ENDIANNESS: Register = reg(0x0208, 4, "Protocol_Endianess");
    /// Endianness of the device's implementation registers; little endian only (RO).
    pub const IMPLEMENTATION_ENDIANNESS: Register = reg(0x020C, 4, "Implementation_Endianess");
    /// Device software interface version string (GenCP 1.1+, capability bit 14 per cameleon; RO).
    /// (cameleon only.)
    pub const DEVICE_SOFTWARE_INTERFACE_VERSION: Register = reg(0x0210, 64, "Device_Software_Interface_Version");

    /// Every ABRM register in address order.
    pub const ALL: &[Register] = &[
        GENCP_VERSION,
        MANUFACTURER_NAME,
        MODEL_NAME,
        FAMILY_NAME,
        DEVICE_VERSION,
        MANUFACTURER_INFO,
        SERIAL_NUMBER,
        USER_DEFINED_NAME,
        DEVICE_CAPABILITY,
        MAXIMUM_DEVICE_RESPONSE_TIME,
        MANIFEST_TABLE_ADDRESS,
        SBRM_ADDRESS,
        DEVICE_CONFIGURATION,
        HEARTBEAT_TIMEOUT,
        MESSAGE_CHANNEL_ID,
        TIMESTAMP,
        TIMESTAMP_LATCH,
        TIMESTAMP_INCREMENT,
        ACCESS_PRIVILEGE,
        PROTOCOL_ENDIANNESS,
        IMPLEMENTATION_ENDIANNESS,
        DEVICE_SOFTWARE_INTERFACE_VERSION,
    ];
}

/// Bits of `ABRM.Device_Capability`, as documented by cameleon's emulator register map
/// (`device/src/u3v/emulator/.../memory.rs`). Not in Wireshark or Aravis: treat as single-source.
pub mod capability {
    /// Bit 0: User_Defined_Name is supported.
    pub const USER_DEFINED_NAME: u64 = 1 << 0;
    /// Bit 1: Access privilege and heartbeat are supported.
    pub const ACCESS_PRIVILEGE: u64 = 1 << 1;
    /// Bit 2: a message (event) channel is supported.
    pub const MESSAGE_CHANNEL: u64 = 1 << 2;
    /// Bit 3: Timestamp is supported.
    pub const TIMESTAMP: u64 = 1 << 3;
    /// Bits 7..4: string encoding of the ABRM strings (0 = ASCII).
    pub const STRING_ENCODING_MASK: u64 = 0xF << 4;
    /// Bit 8: Family_Name is supported.
    pub const FAMILY_NAME: u64 = 1 << 8;
    /// Bit 9: the SBRM is supported (always set on U3V devices).
    pub const SBRM: u64 = 1 << 9;
    /// Bit 10: the endianness registers are supported.
    pub const ENDIANNESS_REGISTER: u64 = 1 << 10;
    /// Bit 11: WRITEMEM_ACK carries the "length written" field.
    pub const WRITTEN_LENGTH_FIELD: u64 = 1 << 11;
    /// Bit 12: multiple events per event command.
    pub const MULTI_EVENT: u64 = 1 << 12;
    /// Bit 13: stacked READMEM/WRITEMEM commands.
    pub const STACKED_COMMANDS: u64 = 1 << 13;
}

/// Technology Specific Bootstrap Register Map (U3V SBRM); offsets from `ABRM.SBRM_Address`.
pub mod sbrm {
    use super::{reg, Register};

    /// U3V version the device complies with, major << 16 | minor (RO).
    pub const U3V_VERSION: Register = reg(0x0000, 4, "U3V_Version");
    /// Features of the control channel (RO).
    pub const U3VCP_CAPABILITY: Register = reg(0x0004, 8, "U3VCP_Capability_Register");
    /// Configuration of control channel features (RW).
    pub const U3VCP_CONFIGURATION: Register = reg(0x000C, 8, "U3VCP_Configuration_Register");
    /// Largest command transfer in bytes the device accepts (RO).
    pub const MAXIMUM_COMMAND_TRANSFER_LENGTH: Register = reg(0x0014, 4, "Maximum_Command_Transfer_Length");
    /// Largest acknowledge transfer in bytes the device sends (RO).
    pub const MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH: Register = reg(0x0018, 4, "Maximum_Acknowledge_Transfer_Length");
    /// Number of stream channels, each with its own SIRM (RO).
    pub const NUMBER_OF_STREAM_CHANNELS: Register = reg(0x001C, 4, "Number_of_Stream_Channels");
    /// Address of the first SIRM (RO).
    pub const SIRM_ADDRESS: Register = reg(0x0020, 8, "SIRM_Address");
    /// Length of each SIRM (RO).
    pub const SIRM_LENGTH: Register = reg(0x0028, 4, "SIRM_Length");
    /// Address of the EIRM (RO).
    pub const EIRM_ADDRESS: Register = reg(0x002C, 8, "EIRM_Address");
    /// Length of the EIRM (RO).
    pub const EIRM_LENGTH: Register = reg(0x0034, 4, "EIRM_Length");
    /// Address of the IIDC2 register set (RO).
    pub const IIDC2_ADDRESS: Register = reg(0x0038, 8, "IIDC2_Address");
    /// Current USB link speed (RO). Value encoding not verified (see README).
    pub const CURRENT_SPEED: Register = reg(0x0040, 4, "Current_Speed");

    /// Every SBRM register in offset order.
    pub const ALL: &[Register] = &[
        U3V_VERSION,
        U3VCP_CAPABILITY,
        U3VCP_CONFIGURATION,
        MAXIMUM_COMMAND_TRANSFER_LENGTH,
        MAXIMUM_ACKNOWLEDGE_TRANSFER_LENGTH,
        NUMBER_OF_STREAM_CHANNELS,
        SIRM_ADDRESS,
        SIRM_LENGTH,
        EIRM_ADDRESS,
        EIRM_LENGTH,
        IIDC2_ADDRESS,
        CURRENT_SPEED,
    ];
}

/// Streaming Interface Register Map (U3V SIRM); offsets from `SBRM.SIRM_Address`.
pub mod sirm {
    use super::{reg, Register};

    /// Stream interface information; bits 31..24 = log2 of the payload size alignment (RO).
    pub const SI_INFO: Register = reg(0x0000, 4, "SI_Info");
    /// Stream interface control; bit 0 = stream enable (RW).
    pub const SI_CONTROL: Register = reg(0x0004, 4, "SI_Control");
    /// Payload size in bytes of one block with the current settings (RO).
    pub const SI_REQUIRED_PAYLOAD_SIZE: Register = reg(0x0008, 8, "SI_Required_Payload_Size");
    /// Largest leader the device will send (RO).
    pub const SI_REQUIRED_LEADER_SIZE: Register = reg(0x0010, 4, "SI_Required_Leader_Size");
    /// Largest trailer the device will send (RO).
    pub const SI_REQUIRED_TRAILER_SIZE: Register = reg(0x0014, 4, "SI_Required_Trailer_Size");
    /// Size of the host's leader buffer (RW).
    pub const SI_MAXIMUM_LEADER_SIZE: Register = reg(0x0018, 4, "SI_Maximum_Leader_Size");
    /// Size of each full payload transfer (RW).
    pub const SI_PAYLOAD_TRANSFER_SIZE: Register = reg(0x001C, 4, "SI_Payload_Transfer_Size");
    /// Number of full payload transfers (RW).
    pub const SI_PAYLOAD_TRANSFER_COUNT: Register = reg(0x0020, 4, "SI_Payload_Transfer_Count");
    /// Size of the first final payload transfer (RW).
    pub const SI_PAYLOAD_FINAL_TRANSFER1_SIZE: Register = reg(0x0024, 4, "SI_Payload_Final_Transfer1_Size");
    /// Size of the second final payload transfer (RW).
    pub const SI_PAYLOAD_FINAL_TRANSFER2_SIZE: Register = reg(0x0028, 4, "SI_Payload_Final_Transfer2_Size");
    /// Size of the host's trailer buffer (RW).
    pub const SI_MAXIMUM_TRAILER_SIZE: Register = reg(0x002C, 4, "SI_Maximum_Trailer_Size");

    /// SI_Control bit 0: the device streams while set. (Aravis `ARV_SIRM_CONTROL_STREAM_ENABLE`.)
    pub const CONTROL_STREAM_ENABLE: u32 = 1 << 0;
    /// SI_Info bits 31..24: payload size alignment exponent. (Aravis `ARV_SI_INFO_ALIGNMENT_MASK/SHIFT`.)
    pub const INFO_ALIGNMENT_MASK: u32 = 0xFF00_0000;
    /// Shift of the alignment exponent in SI_Info.
    pub const INFO_ALIGNMENT_SHIFT: u32 = 24;

    /// Every SIRM register in offset order.
    pub const ALL: &[Register] = &[
        SI_INFO,
        SI_CONTROL,
        SI_REQUIRED_PAYLOAD_SIZE,
        SI_REQUIRED_LEADER_SIZE,
        SI_REQUIRED_TRAILER_SIZE,
        SI_MAXIMUM_LEADER_SIZE,
        SI_PAYLOAD_TRANSFER_SIZE,
        SI_PAYLOAD_TRANSFER_COUNT,
        SI_PAYLOAD_FINAL_TRANSFER1_SIZE,
        SI_PAYLOAD_FINAL_TRANSFER2_SIZE,
        SI_MAXIMUM_TRAILER_SIZE,
    ];
}

/// Event Interface Register Map (U3V EIRM); offsets from `SBRM.EIRM_Address`. (Wireshark, cameleon.)
pub mod eirm {
    use super::{reg, Register};

    /// Event interface control (RW).
    pub const EI_CONTROL: Register = reg(0x0000, 4, "EI_Control");
    /// Largest event transfer the device sends (RO).
    pub const MAXIMUM_EVENT_TRANSFER_LENGTH: Register = reg(0x0004, 4, "Maximum_Event_Transfer_Length");
    /// Test event generation control (RW).
    pub const EVENT_TEST_CONTROL: Register = reg(0x0008, 4, "Event_Test_Control");

    /// Every EIRM register in offset order.
    pub const ALL: &[Register] = &[EI_CONTROL, MAXIMUM_EVENT_TRANSFER_LENGTH, EVENT_TEST_CONTROL];
}

/// Decodes a fixed-size ABRM string register: bytes up to the first NUL (or all 64), as UTF-8
/// (ASCII is the default capability encoding).
pub fn decode_string<'a>(bytes: &'a [u8], field: &'static str) -> Result<&'a str, Error> {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    core::str::from_utf8(&bytes[..end]).map_err(|_| Error::BadString {
        what: "ABRM string register",
        field,
    })
}

/// Encodes `s` into a NUL-padded string register of `N` bytes; at least one NUL must remain.
pub fn encode_string<const N: usize>(s: &str, field: &'static str) -> Result<[u8; N], Error> {
    if s.len() >= N {
        return Err(Error::TooLarge {
            what: "ABRM string register",
            field,
            value: s.len() as u64,
            max: N as u64 - 1,
        });
    }
    let mut out = [0u8; N];
    out[..s.len()].copy_from_slice(s.as_bytes());
    Ok(out)
}
