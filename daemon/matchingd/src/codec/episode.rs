//! Episode control (client → matcher, request/response; the matcher → policy, planner and sim as
//! the episode state): start an episode imitating 1..=`MAX_DEMOS` persisted demos, or stop it;
//! and the matcher's acknowledgement.

use matching_ipc_schema::{EpisodeAck, EpisodeControl, MAX_DEMOS, MessageHeader, episode};

use super::{Rejection, check_count, check_header};

/// An episode command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EpisodeCommand {
    /// Start episode `episode_id`, imitating `demo_ids`.
    Start {
        /// The episode (not 0: 0 means "no episode").
        episode_id: u64,
        /// The persisted demos it imitates.
        demo_ids: Vec<u64>,
    },
    /// Stop episode `episode_id`: the planner holds the arm.
    Stop {
        /// The episode.
        episode_id: u64,
    },
}

impl EpisodeCommand {
    /// The episode it names.
    pub fn episode_id(&self) -> u64 {
        match self {
            EpisodeCommand::Start { episode_id, .. } | EpisodeCommand::Stop { episode_id } => {
                *episode_id
            }
        }
    }

    /// The episode it starts, if it starts one.
    pub fn started(&self) -> Option<u64> {
        match self {
            EpisodeCommand::Start { episode_id, .. } => Some(*episode_id),
            EpisodeCommand::Stop { .. } => None,
        }
    }
}

/// The acknowledgement of `control`: status code `status`, sent at `now_nanos`.
pub fn encode_ack(control: &EpisodeControl, status: u32, now_nanos: u64) -> EpisodeAck {
    EpisodeAck {
        header: MessageHeader::new(control.header.sequence, now_nanos),
        episode_id: control.episode_id,
        status,
        reserved: 0,
    }
}

/// The wire message of `command` (demos past `MAX_DEMOS` are cut).
pub fn encode(command: &EpisodeCommand, header: MessageHeader) -> EpisodeControl {
    let mut wire = EpisodeControl {
        header,
        episode_id: command.episode_id(),
        ..EpisodeControl::default()
    };
    match command {
        EpisodeCommand::Start { demo_ids, .. } => {
            let n = demo_ids.len().min(MAX_DEMOS);
            wire.command = episode::START;
            wire.demo_count = n as u32;
            wire.demo_ids[..n].copy_from_slice(&demo_ids[..n]);
        }
        EpisodeCommand::Stop { .. } => wire.command = episode::STOP,
    }
    wire
}

/// The command `wire` carries, checked against the receiver's clock `now_nanos` (see
/// [`check_header`]): a known command, at most `MAX_DEMOS` demos, a start naming an episode
/// other than 0.
pub fn decode(wire: &EpisodeControl, now_nanos: Option<u64>) -> Result<EpisodeCommand, Rejection> {
    check_header(&wire.header, now_nanos)?;
    match wire.command {
        episode::START => {
            let n = check_count(wire.demo_count, MAX_DEMOS, "demo_count")?;
            if wire.episode_id == 0 {
                return Err(Rejection::UnknownCode {
                    field: "episode_id",
                    code: 0,
                });
            }
            Ok(EpisodeCommand::Start {
                episode_id: wire.episode_id,
                demo_ids: wire.demo_ids[..n].to_vec(),
            })
        }
        episode::STOP => Ok(EpisodeCommand::Stop {
            episode_id: wire.episode_id,
        }),
        code => Err(Rejection::UnknownCode {
            field: "command",
            code,
        }),
    }
}

#[cfg(test)]
mod tests {
    use matching_ipc_schema::SCHEMA_VERSION;
    use proptest::prelude::*;

    use super::*;

    fn command() -> impl Strategy<Value = EpisodeCommand> {
        prop_oneof![
            (1u64.., prop::collection::vec(any::<u64>(), 0..=MAX_DEMOS)).prop_map(
                |(episode_id, demo_ids)| EpisodeCommand::Start {
                    episode_id,
                    demo_ids
                }
            ),
            any::<u64>().prop_map(|episode_id| EpisodeCommand::Stop { episode_id }),
        ]
    }

    proptest! {
        #[test]
        fn a_command_round_trips(sent in command(), stamp in 0u64..1 << 62) {
            let back = decode(&encode(&sent, MessageHeader::new(5, stamp)), Some(stamp)).unwrap();
            prop_assert_eq!(back, sent);
        }
    }

    #[test]
    fn the_ack_answers_its_command() {
        let stop = encode(
            &EpisodeCommand::Stop { episode_id: 7 },
            MessageHeader::new(12, 3),
        );
        let ack = encode_ack(&stop, 2, 40);
        assert_eq!(
            (ack.header.sequence, ack.header.capture_stamp_nanos),
            (12, 40)
        );
        assert_eq!((ack.episode_id, ack.status), (7, 2));
    }

    #[test]
    fn each_rejection_reason() {
        let now = 1_000;
        let start = EpisodeCommand::Start {
            episode_id: 7,
            demo_ids: vec![1],
        };
        let good = encode(&start, MessageHeader::new(1, now));
        assert_eq!(decode(&good, Some(now)), Ok(start.clone()));
        let mut version = good;
        version.header.schema_version = SCHEMA_VERSION + 3;
        assert_eq!(
            decode(&version, Some(now)),
            Err(Rejection::UnknownVersion(SCHEMA_VERSION + 3))
        );
        let mut unknown = good;
        unknown.command = 9;
        assert_eq!(
            decode(&unknown, Some(now)),
            Err(Rejection::UnknownCode {
                field: "command",
                code: 9
            })
        );
        let mut many = good;
        many.demo_count = MAX_DEMOS as u32 + 1;
        assert!(matches!(
            decode(&many, Some(now)),
            Err(Rejection::OverCapacity {
                field: "demo_count",
                ..
            })
        ));
        let mut zero = good;
        zero.episode_id = 0;
        assert!(matches!(
            decode(&zero, Some(now)),
            Err(Rejection::UnknownCode {
                field: "episode_id",
                ..
            })
        ));
        let future = encode(&start, MessageHeader::new(1, now + 3_600_000_000_000));
        assert!(matches!(
            decode(&future, Some(now)),
            Err(Rejection::FutureStamp { .. })
        ));
    }
}
