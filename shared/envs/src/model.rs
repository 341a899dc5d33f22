//! What every task does with its compiled MuJoCo model alike: the MJCF header, looking up the
//! named elements the env reads, and surfacing MuJoCo's silent resets of an unstable state.

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase, MjtWarning};

use dvac_core::EnvError;

/// The MJCF of a task up to its floor: model name, compiler, `implicitfast` at `timestep`, an
/// offscreen buffer, a light and the floor plane (`contype 1 / conaffinity 1`). The task writes
/// the rest of the world body after it.
pub(crate) fn header(name: &str, timestep: f64) -> String {
    format!(
        r#"<mujoco model="dvac-{name}">
  <compiler angle="radian"/>
  <option timestep="{timestep}" integrator="implicitfast"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3.5 3.5 0.1" rgba="0.85 0.85 0.85 1" contype="1" conaffinity="1"/>
"#
    )
}

/// Named elements of a compiled model, as the indices an env reads every step.
pub(crate) struct Lookup<'m>(pub(crate) &'m MjModel);

impl Lookup<'_> {
    /// The id of element `name` of `kind`.
    pub(crate) fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, String> {
        self.0.name_to_id(kind, name).ok_or_else(|| format!("the model has no {name:?}"))
    }

    /// The mocap index of body `name`.
    pub(crate) fn mocap(&self, name: &str) -> Result<usize, String> {
        let body = self.id(MjtObjBase::mjOBJ_BODY, name)?;
        usize::try_from(self.0.body_mocapid()[body]).map_err(|_| format!("{name:?} is not a mocap body"))
    }

    /// Where sensor `name`'s readings start in `sensordata`.
    pub(crate) fn sensor(&self, name: &str) -> Result<usize, String> {
        let sensor = self.id(MjtObjBase::mjOBJ_SENSOR, name)?;
        usize::try_from(self.0.sensor_adr()[sensor]).map_err(|_| format!("sensor {name:?} has no address"))
    }

    /// Where joint `name`'s coordinates start in `qpos`.
    pub(crate) fn qpos(&self, name: &str) -> Result<usize, String> {
        let joint = self.id(MjtObjBase::mjOBJ_JOINT, name)?;
        usize::try_from(self.0.jnt_qposadr()[joint]).map_err(|_| format!("joint {name:?} has no qpos address"))
    }
}

/// MuJoCo counts bad qpos/qvel/qacc and silently resets the state; this surfaces a new one as
/// an error. `seen` is the count already reported in this episode (0 after a reset).
///
/// # Errors
/// [`EnvError::Diverged`] when the count has grown since `seen`.
pub(crate) fn check_stable(data: &MjData<Arc<MjModel>>, seen: &mut i32) -> Result<(), EnvError> {
    let warnings = data.warning();
    let bad = [MjtWarning::mjWARN_BADQPOS, MjtWarning::mjWARN_BADQVEL, MjtWarning::mjWARN_BADQACC]
        .iter()
        .map(|&w| warnings[w as usize].number)
        .sum::<i32>();
    if bad > *seen {
        *seen = bad;
        return Err(EnvError::Diverged {
            reason: format!("MuJoCo reported unstable simulation at t = {:.3} s", data.time()),
        });
    }
    Ok(())
}
