//! Observation and action widths of the registered tasks, for processes that must size networks
//! without linking a physics engine (the learner). `dvac-envs`' tests check this table against
//! the real task specs.

/// `(obs_dim, act_dim)` of every registered task, by registry name.
pub const TASK_DIMS: [(&str, usize, usize); 5] =
    [("PointGoal1", 24, 2), ("CarGoal1", 24, 2), ("PointButton1", 56, 2), ("CarButton1", 56, 2), ("JackalNav", 32, 2)];

/// `(obs_dim, act_dim)` of the task called `name`, or `None` for an unknown name.
pub fn task_dims(name: &str) -> Option<(usize, usize)> {
    TASK_DIMS.iter().find(|(n, _, _)| *n == name).map(|&(_, o, a)| (o, a))
}

/// The registered task names, comma-separated (for error messages).
pub fn task_names() -> String {
    TASK_DIMS.iter().map(|(n, _, _)| *n).collect::<Vec<_>>().join(", ")
}
