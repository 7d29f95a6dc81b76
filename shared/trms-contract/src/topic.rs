//! The topics of one stack and the services that make it up. Both are closed sets decided
//! at build time: configuration picks which of them run, nothing is discovered at run time.

use serde::{Deserialize, Serialize};

/// The topics of one stack instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Topic {
    Measurement,
    Estimate,
    Command,
    Health,
}

impl Topic {
    pub const ALL: [Topic; 4] = [
        Topic::Measurement,
        Topic::Estimate,
        Topic::Command,
        Topic::Health,
    ];
    /// The three topics of the control loop.
    pub const LOOP: [Topic; 3] = [Topic::Measurement, Topic::Estimate, Topic::Command];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Measurement => "measurement",
            Topic::Estimate => "estimate",
            Topic::Command => "command",
            Topic::Health => "health",
        }
    }

    /// The service that publishes this topic in the loop (health: every service).
    pub fn publisher(self) -> Option<ServiceId> {
        match self {
            Topic::Measurement => Some(ServiceId::Plant),
            Topic::Estimate => Some(ServiceId::Observer),
            Topic::Command => Some(ServiceId::Controller),
            Topic::Health => None,
        }
    }

    /// The loop services that receive this topic (besides the logger and any extra
    /// subscribers): the observer needs the commands too, for delta1 of the previous tick.
    pub fn loop_receivers(self) -> &'static [ServiceId] {
        match self {
            Topic::Measurement => &[ServiceId::Observer],
            Topic::Estimate => &[ServiceId::Controller],
            Topic::Command => &[ServiceId::Plant, ServiceId::Observer],
            Topic::Health => &[],
        }
    }
}

/// The processes of a stack.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum ServiceId {
    Plant,
    Observer,
    Controller,
    Logger,
    /// The zenoh bridge (optional, `[bridge] enabled`): outside the loop's graph, it attaches
    /// over iceoryx2 like a tool and reports its health like a service.
    Bridge,
}

impl ServiceId {
    /// In start-up order of `trms run` reversed: the plant starts the clock, so it starts last.
    pub const ALL: [ServiceId; 5] = [
        ServiceId::Plant,
        ServiceId::Observer,
        ServiceId::Controller,
        ServiceId::Logger,
        ServiceId::Bridge,
    ];
    /// The services of the loop and its log: every stack has these (the bridge is optional).
    pub const CORE: [ServiceId; 4] = [
        ServiceId::Plant,
        ServiceId::Observer,
        ServiceId::Controller,
        ServiceId::Logger,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ServiceId::Plant => "plant",
            ServiceId::Observer => "observer",
            ServiceId::Controller => "controller",
            ServiceId::Logger => "logger",
            ServiceId::Bridge => "bridge",
        }
    }

    /// The service's executable (installed next to `trms`).
    pub fn binary(self) -> &'static str {
        match self {
            ServiceId::Plant => "trms-plant",
            ServiceId::Observer => "trms-observer",
            ServiceId::Controller => "trms-controller",
            ServiceId::Logger => "trms-logger",
            ServiceId::Bridge => "trms-bridge",
        }
    }

    /// The code carried in [`HealthV1::service`](crate::samples::HealthV1).
    pub fn code(self) -> u32 {
        match self {
            ServiceId::Plant => 1,
            ServiceId::Observer => 2,
            ServiceId::Controller => 3,
            ServiceId::Logger => 4,
            ServiceId::Bridge => 5,
        }
    }

    pub fn from_code(c: u32) -> Option<ServiceId> {
        Self::ALL.into_iter().find(|s| s.code() == c)
    }
}

impl std::fmt::Display for ServiceId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_are_distinct() {
        for s in ServiceId::ALL {
            assert_eq!(ServiceId::from_code(s.code()), Some(s));
        }
        assert_eq!(ServiceId::from_code(0), None);
    }

    #[test]
    fn the_bridge_is_no_loop_receiver() {
        for t in Topic::ALL {
            assert!(!t.loop_receivers().contains(&ServiceId::Bridge), "{t:?}");
            assert_ne!(t.publisher(), Some(ServiceId::Bridge), "{t:?}");
        }
    }

    #[test]
    fn every_loop_topic_has_a_loop_receiver() {
        for t in Topic::LOOP {
            assert!(!t.loop_receivers().is_empty(), "{t:?}");
        }
    }
}
