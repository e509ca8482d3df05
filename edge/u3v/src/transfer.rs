//! Payload transfer sizing: how a host splits one block's payload into bulk-in transfers and tells the
//! device through the SIRM (`SI_Payload_Transfer_Size`, `_Count`, `_Final_Transfer1_Size`,
//! `_Final_Transfer2_Size`, `SI_Maximum_Leader_Size`, `SI_Maximum_Trailer_Size`).
//!
//! The rule, as Aravis (`arv_uv_stream_start_thread` in `src/arvuvstream.c`) and cameleon
//! (`ControlHandle::enable_streaming`) both implement it:
//!
//! 1. `alignment = 1 << SI_Info[31:24]`; every transfer size is a multiple of it.
//! 2. `transfer_size = floor(max_transfer_size / alignment) * alignment` (the host's largest transfer).
//! 3. `transfer_count = required_payload_size / transfer_size` (integer division).
//! 4. `final_transfer1_size = align_up(required_payload_size % transfer_size, alignment)`.
//! 5. `final_transfer2_size = 0`.
//! 6. `maximum_leader_size = align_up(SI_Required_Leader_Size, alignment)`, or `transfer_size` when the
//!    device reports 0; the same for the trailer.
//!
//! The device sends `transfer_count` full transfers, then the remainder (a short packet ends the final
//! transfer early when the remainder is not aligned). `transfer_size * count + final1 + final2` is
//! therefore at least the required payload size.

use crate::registers::sirm;
use crate::Error;

const WHAT: &str = "payload transfer sizing";

/// `x` rounded up to a multiple of `alignment` (a power of two), or `None` on overflow or for an
/// alignment of 0.
pub const fn align_up(x: u64, alignment: u32) -> Option<u64> {
    let a = alignment as u64;
    if a == 0 {
        return None;
    }
    match x.checked_add(a - 1) {
        Some(v) => Some(v / a * a),
        None => None,
    }
}

/// The payload alignment in bytes from an `SI_Info` register value.
pub fn alignment_from_si_info(si_info: u32) -> Result<u32, Error> {
    let exp = (si_info & sirm::INFO_ALIGNMENT_MASK) >> sirm::INFO_ALIGNMENT_SHIFT;
    1u32.checked_shl(exp).ok_or(Error::TooLarge {
        what: WHAT,
        field: "SI_Info alignment exponent",
        value: exp.into(),
        max: 31,
    })
}

/// The SIRM transfer settings for one block layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct StreamTransfers {
    /// `SI_Maximum_Leader_Size`: size of the leader transfer buffer.
    pub leader_size: u32,
    /// `SI_Payload_Transfer_Size`.
    pub payload_transfer_size: u32,
    /// `SI_Payload_Transfer_Count`.
    pub payload_transfer_count: u32,
    /// `SI_Payload_Final_Transfer1_Size`.
    pub payload_final_transfer1_size: u32,
    /// `SI_Payload_Final_Transfer2_Size`.
    pub payload_final_transfer2_size: u32,
    /// `SI_Maximum_Trailer_Size`: size of the trailer transfer buffer.
    pub trailer_size: u32,
}

impl StreamTransfers {
    /// Applies the rule above to the SIRM's required sizes and the host's largest bulk transfer.
    pub fn compute(
        required_payload_size: u64,
        required_leader_size: u32,
        required_trailer_size: u32,
        max_transfer_size: u32,
        alignment: u32,
    ) -> Result<Self, Error> {
        if alignment == 0 || !alignment.is_power_of_two() {
            return Err(Error::Inconsistent {
                what: WHAT,
                field: "alignment",
                value: alignment.into(),
                why: "must be a power of two",
            });
        }
        let transfer_size = max_transfer_size / alignment * alignment;
        if transfer_size == 0 {
            return Err(Error::Inconsistent {
                what: WHAT,
                field: "max_transfer_size",
                value: max_transfer_size.into(),
                why: "smaller than the device's alignment",
            });
        }
        let count = required_payload_size / transfer_size as u64;
        let count = u32::try_from(count).map_err(|_| Error::TooLarge {
            what: WHAT,
            field: "SI_Payload_Transfer_Count",
            value: count,
            max: u32::MAX as u64,
        })?;
        let rest = required_payload_size % transfer_size as u64;
        // rest < transfer_size <= u32::MAX and transfer_size is aligned, so this fits.
        let final1 = align_up(rest, alignment).unwrap_or(0) as u32;
        let fit = |required: u32, field| -> Result<u32, Error> {
            if required == 0 {
                return Ok(transfer_size);
            }
            align_up(required.into(), alignment)
                .and_then(|v| u32::try_from(v).ok())
                .ok_or(Error::TooLarge {
                    what: WHAT,
                    field,
                    value: required.into(),
                    max: u32::MAX as u64,
                })
        };
        Ok(Self {
            leader_size: fit(required_leader_size, "SI_Required_Leader_Size")?,
            payload_transfer_size: transfer_size,
            payload_transfer_count: count,
            payload_final_transfer1_size: final1,
            payload_final_transfer2_size: 0,
            trailer_size: fit(required_trailer_size, "SI_Required_Trailer_Size")?,
        })
    }

    /// Total bytes the payload transfers can hold.
    pub const fn payload_capacity(&self) -> u64 {
        self.payload_transfer_size as u64 * self.payload_transfer_count as u64
            + self.payload_final_transfer1_size as u64
            + self.payload_final_transfer2_size as u64
    }

    /// The payload transfer sizes in the order the host queues them (zero-sized finals left out).
    pub fn payload_transfer_sizes(&self) -> impl Iterator<Item = u32> + '_ {
        core::iter::repeat_n(self.payload_transfer_size, self.payload_transfer_count as usize).chain(
            [self.payload_final_transfer1_size, self.payload_final_transfer2_size]
                .into_iter()
                .filter(|&s| s != 0),
        )
    }
}
