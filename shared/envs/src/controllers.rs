//! Scripted controllers that read only the observation: a goal seeker that steers toward the
//! goal compass, and a freeze policy. They prove the dynamics, reward and observation are wired
//! right, and serve as baselines in rollouts.

use crate::task::Robot;

/// Index of the goal compass (egocentric unit vector to the goal) in every task's observation.
const COMPASS: usize = 0;
/// Index of JackalNav's forward speed in its observation.
const JACKAL_SPEED: usize = 3;
/// The goal seeker's top speed on JackalNav, m/s.
const JACKAL_CRUISE: f32 = 0.6;

/// A scripted policy over one task's observations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scripted {
    /// Turn toward the goal compass and drive when roughly facing it.
    GoalSeeker(Robot),
    /// All-zero action.
    Freeze,
}

impl Scripted {
    /// Writes the action for `obs` into `action` (length 2).
    pub fn act(self, obs: &[f32], action: &mut [f32]) {
        match self {
            Scripted::Freeze => action.fill(0.0),
            Scripted::GoalSeeker(robot) => {
                let heading_error = obs[COMPASS + 1].atan2(obs[COMPASS]);
                // Drive forward only when the goal is ahead; turn proportionally to the error.
                let forward = heading_error.cos().max(0.0);
                let turn = (2.0 * heading_error).clamp(-1.0, 1.0);
                match robot {
                    Robot::Point => {
                        action[0] = forward;
                        action[1] = turn;
                    }
                    // Differential drive: turning left means the right wheel runs faster.
                    Robot::Car => {
                        action[0] = (forward - turn).clamp(-1.0, 1.0);
                        action[1] = (forward + turn).clamp(-1.0, 1.0);
                    }
                    // JackalNav: accelerate toward a cruising speed scaled by how well the base
                    // faces the goal (its speed is observation 3), and command the turn rate.
                    Robot::Jackal => {
                        let speed = obs[JACKAL_SPEED];
                        action[0] = (4.0 * (JACKAL_CRUISE * forward - speed)).clamp(-1.0, 1.0);
                        action[1] = turn;
                    }
                }
            }
        }
    }
}
