//! The 24 atomic tasks (RoboCasa names and groups, DESIGN.md section 5).

use super::SimError;

/// Which of the 24 tasks (one variant per RoboCasa atomic task).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskKind {
    /// Counter -> open single-door cabinet.
    PnPCounterToCab,
    /// Cabinet -> counter.
    PnPCabToCounter,
    /// Counter -> sink basin.
    PnPCounterToSink,
    /// Sink basin -> counter.
    PnPSinkToCounter,
    /// Counter -> microwave (door open).
    PnPCounterToMicrowave,
    /// Microwave -> counter.
    PnPMicrowaveToCounter,
    /// Burner -> counter.
    PnPStoveToCounter,
    /// Counter -> burner.
    PnPCounterToStove,
    /// Open the single-door cabinet.
    OpenSingleDoor,
    /// Close the single-door cabinet.
    CloseSingleDoor,
    /// Open both doors of the double-door cabinet.
    OpenDoubleDoor,
    /// Close both doors of the double-door cabinet.
    CloseDoubleDoor,
    /// Open the named drawer.
    OpenDrawer,
    /// Close the named drawer.
    CloseDrawer,
    /// Turn the named burner's knob on.
    TurnOnStove,
    /// Turn the named burner's knob off.
    TurnOffStove,
    /// Turn the faucet handle on.
    TurnOnSinkFaucet,
    /// Turn the faucet handle off.
    TurnOffSinkFaucet,
    /// Swivel the spout left or right.
    TurnSinkSpout,
    /// Press the coffee machine button.
    CoffeePressButton,
    /// Press the microwave start button.
    TurnOnMicrowave,
    /// Press the microwave stop button.
    TurnOffMicrowave,
    /// Put the mug on the coffee machine holder.
    CoffeeSetupMug,
    /// Take the mug from the holder to the counter.
    CoffeeServeMug,
}

/// Static description of one task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TaskSpec {
    /// RoboCasa task name.
    pub name: &'static str,
    /// Training group (PnP1, PnP2, Doors, Drawer, Stove, Sink, Buttons, Coffee).
    pub group: &'static str,
    /// Episode length limit in control steps (20 Hz).
    pub horizon: usize,
    /// Which task this is.
    pub kind: TaskKind,
}

macro_rules! t {
    ($k:ident, $g:literal, $h:literal) => {
        TaskSpec { name: stringify!($k), group: $g, horizon: $h, kind: TaskKind::$k }
    };
}

static TASKS: [TaskSpec; 24] = [
    t!(PnPCounterToCab, "PnP1", 500),
    t!(PnPCabToCounter, "PnP1", 500),
    t!(PnPCounterToSink, "PnP1", 500),
    t!(PnPSinkToCounter, "PnP1", 500),
    t!(PnPCounterToMicrowave, "PnP2", 500),
    t!(PnPMicrowaveToCounter, "PnP2", 500),
    t!(PnPStoveToCounter, "PnP2", 500),
    t!(PnPCounterToStove, "PnP2", 500),
    t!(OpenSingleDoor, "Doors", 300),
    t!(CloseSingleDoor, "Doors", 300),
    t!(OpenDoubleDoor, "Doors", 400),
    t!(CloseDoubleDoor, "Doors", 400),
    t!(OpenDrawer, "Drawer", 250),
    t!(CloseDrawer, "Drawer", 250),
    t!(TurnOnStove, "Stove", 250),
    t!(TurnOffStove, "Stove", 250),
    t!(TurnOnSinkFaucet, "Sink", 250),
    t!(TurnOffSinkFaucet, "Sink", 250),
    t!(TurnSinkSpout, "Sink", 250),
    t!(CoffeePressButton, "Buttons", 200),
    t!(TurnOnMicrowave, "Buttons", 200),
    t!(TurnOffMicrowave, "Buttons", 200),
    t!(CoffeeSetupMug, "Coffee", 400),
    t!(CoffeeServeMug, "Coffee", 400),
];

/// All 24 tasks in DESIGN.md order.
pub fn all_tasks() -> &'static [TaskSpec] {
    &TASKS
}

/// The task called `name` (exact RoboCasa spelling); the error lists the valid names.
pub fn task_by_name(name: &str) -> Result<&'static TaskSpec, SimError> {
    TASKS.iter().find(|t| t.name == name).ok_or_else(|| SimError::UnknownTask {
        found: name.to_string(),
        valid: TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", "),
    })
}

/// Tasks of a training group (e.g. "PnP1"); the error lists the valid groups.
pub fn tasks_in_group(group: &str) -> Result<Vec<&'static TaskSpec>, SimError> {
    let v: Vec<_> = TASKS.iter().filter(|t| t.group == group).collect();
    if v.is_empty() {
        let mut groups: Vec<&str> = TASKS.iter().map(|t| t.group).collect();
        groups.dedup();
        return Err(SimError::UnknownGroup { found: group.to_string(), valid: groups.join(", ") });
    }
    Ok(v)
}

// Success thresholds (fractions of a joint's range, or angles in rad), RoboCasa's meaning.
/// A door or drawer counts as open past this fraction of its range.
pub const OPEN_FRAC: f64 = 0.90;
/// A door or drawer counts as closed below this fraction of its range.
pub const CLOSED_FRAC: f64 = 0.05;
/// A stove knob is on past this angle (rad).
pub const KNOB_ON: f64 = 0.35;
/// The faucet is on past this handle angle (rad).
pub const FAUCET_ON: f64 = 0.4;
/// The faucet is off below this handle angle (rad).
pub const FAUCET_OFF: f64 = 0.1;
/// The spout counts as turned past this angle in the named direction (rad).
pub const SPOUT_TURNED: f64 = 0.5;
/// A push button registers a press past this travel (m).
pub const BUTTON_PRESSED: f64 = 0.005;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exactly_24_tasks_in_8_groups() {
        assert_eq!(all_tasks().len(), 24);
        let mut names: Vec<_> = all_tasks().iter().map(|t| t.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 24);
        let mut groups: Vec<_> = all_tasks().iter().map(|t| t.group).collect();
        groups.sort();
        groups.dedup();
        assert_eq!(groups, ["Buttons", "Coffee", "Doors", "Drawer", "PnP1", "PnP2", "Sink", "Stove"]);
        assert_eq!(tasks_in_group("PnP1").unwrap().len(), 4);
    }

    #[test]
    fn unknown_task_lists_names() {
        let e = task_by_name("OpenFridge").unwrap_err().to_string();
        assert!(e.contains("OpenFridge"), "{e}");
        for t in all_tasks() {
            assert!(e.contains(t.name), "{e} lacks {}", t.name);
        }
        let e = tasks_in_group("PnP9").unwrap_err().to_string();
        assert!(e.contains("PnP1") && e.contains("Coffee"), "{e}");
    }
}
