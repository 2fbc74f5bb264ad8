//! Tern's flight modes as MAVLink names them, so that every ground station shows them by
//! name with no setting: PX4's custom-mode numbers (the vehicle announces itself as PX4 by
//! default, whose encoding MAVProxy, QGroundControl and MAVSDK decode), and the standard
//! modes protocol (AVAILABLE_MODES, CURRENT_MODE), which lists them with their names for a
//! station that knows neither autopilot.
//!
//! PX4 packs a mode into HEARTBEAT `custom_mode` as `main << 16 | sub << 24`; MAVSDK and
//! QGroundControl select one with MAV_CMD_DO_SET_MODE (param2 = main, param3 = sub), a
//! station that read AVAILABLE_MODES with SET_MODE (`custom_mode` as listed).

use mavlink::dialects::common::{
    MavModeProperty, MavStandardMode, AVAILABLE_MODES_DATA, CURRENT_MODE_DATA,
};
use mavlink::types::CharArray;
use tern_autopilot::FlightMode;

/// PX4's main mode numbers Tern uses.
pub mod px4 {
    /// PX4's AUTO main mode (its sub-modes: takeoff, loiter = Hold, mission, ...).
    pub const MAIN_AUTO: u8 = 4;
    /// PX4's OFFBOARD main mode.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// PX4's STABILIZED main mode.
    pub const MAIN_STABILIZED: u8 = 7;
    /// PX4's AUTO.LOITER sub-mode ("Hold" in QGroundControl and MAVSDK).
    pub const SUB_AUTO_LOITER: u8 = 3;
}

/// One mode: what it is, its name, and PX4's numbers for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModeInfo {
    /// The vehicle's mode.
    pub mode: FlightMode,
    /// Its name, as PX4's stations show it.
    pub name: &'static str,
    /// PX4 main mode.
    pub main: u8,
    /// PX4 sub-mode (0 where the main mode has none).
    pub sub: u8,
}

impl ModeInfo {
    /// HEARTBEAT `custom_mode` for this mode (PX4's packing).
    pub fn custom_mode(&self) -> u32 {
        (u32::from(self.main) << 16) | (u32::from(self.sub) << 24)
    }
}

/// Every mode the vehicle flies, in AVAILABLE_MODES order (index 1 first).
pub const MODES: [ModeInfo; 3] = [
    ModeInfo {
        mode: FlightMode::Offboard,
        name: "Offboard",
        main: px4::MAIN_OFFBOARD,
        sub: 0,
    },
    ModeInfo {
        mode: FlightMode::Stabilized,
        name: "Stabilized",
        main: px4::MAIN_STABILIZED,
        sub: 0,
    },
    ModeInfo {
        mode: FlightMode::Hold,
        name: "Hold",
        main: px4::MAIN_AUTO,
        sub: px4::SUB_AUTO_LOITER,
    },
];

/// The table entry of `mode`.
pub fn info(mode: FlightMode) -> ModeInfo {
    MODES
        .into_iter()
        .find(|m| m.mode == mode)
        .unwrap_or(MODES[0])
}

/// The mode PX4's `main`/`sub` numbers name (a main mode without sub-modes takes any
/// `sub`, as PX4 does), if the vehicle flies it.
pub fn from_px4(main: u8, sub: u8) -> Option<FlightMode> {
    MODES
        .into_iter()
        .find(|m| m.main == main && (m.sub == 0 || m.sub == sub))
        .map(|m| m.mode)
}

/// The mode a whole `custom_mode` bitfield names (SET_MODE), if the vehicle flies it.
pub fn from_custom_mode(custom_mode: u32) -> Option<FlightMode> {
    from_px4((custom_mode >> 16) as u8, (custom_mode >> 24) as u8)
}

/// AVAILABLE_MODES for the mode at `index` (1-based), if there is one. None of Tern's
/// modes is one of MAVLink's standard modes (they fly attitude only), so each is listed
/// as non-standard, by name.
pub fn available_mode(index: usize) -> Option<AVAILABLE_MODES_DATA> {
    let m = MODES.get(index.checked_sub(1)?)?;
    Some(AVAILABLE_MODES_DATA {
        custom_mode: m.custom_mode(),
        properties: MavModeProperty::empty(),
        number_modes: MODES.len() as u8,
        mode_index: index as u8,
        standard_mode: MavStandardMode::MAV_STANDARD_MODE_NON_STANDARD,
        mode_name: CharArray::from(m.name),
    })
}

/// CURRENT_MODE: the mode flown and the one last asked for (they differ after a
/// failsafe left the requested mode).
pub fn current_mode(flown: FlightMode, intended: FlightMode) -> CURRENT_MODE_DATA {
    CURRENT_MODE_DATA {
        standard_mode: MavStandardMode::MAV_STANDARD_MODE_NON_STANDARD,
        custom_mode: info(flown).custom_mode(),
        intended_custom_mode: info(intended).custom_mode(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_numbers_round_trip_and_hold_is_auto_loiter() {
        for m in MODES {
            assert_eq!(from_custom_mode(m.custom_mode()), Some(m.mode));
            assert_eq!(from_px4(m.main, m.sub), Some(m.mode));
        }
        // PX4's own encoding of AUTO.LOITER, as MAVSDK's offboard.stop() asks for it.
        assert_eq!(info(FlightMode::Hold).custom_mode(), 0x0304_0000);
        assert_eq!(from_px4(4, 3), Some(FlightMode::Hold));
        // Other AUTO sub-modes (mission, RTL, land) and other main modes are not flown.
        assert_eq!(from_px4(4, 4), None);
        assert_eq!(from_px4(4, 5), None);
        assert_eq!(from_px4(1, 0), None);
        assert_eq!(from_px4(3, 0), None);
        // Offboard and Stabilized have no sub-modes: any sub is the same mode.
        assert_eq!(from_px4(6, 9), Some(FlightMode::Offboard));
    }

    #[test]
    fn available_modes_are_indexed_from_one_and_named() {
        assert!(available_mode(0).is_none());
        assert!(available_mode(MODES.len() + 1).is_none());
        let names: Vec<String> = (1..=MODES.len())
            .map(|i| {
                let a = available_mode(i).unwrap();
                assert_eq!(a.mode_index as usize, i);
                assert_eq!(a.number_modes as usize, MODES.len());
                assert_eq!(from_custom_mode(a.custom_mode), Some(MODES[i - 1].mode));
                a.mode_name.to_str().unwrap().to_string()
            })
            .collect();
        assert_eq!(names, ["Offboard", "Stabilized", "Hold"]);
    }
}
