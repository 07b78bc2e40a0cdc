//! Reading MCAP bytes that may be corrupt (a file from disk, a fuzzer's input) without letting a
//! length field decide an allocation: every record, and every chunk compressed or decompressed,
//! is bounded relative to the file's own size, and each chunk's CRC is checked before its
//! records are read. (`mcap::MessageStream` bounds neither: a chunk claiming exabytes
//! uncompressed aborts the process on allocation.)

use std::collections::HashMap;

use mcap::{
    McapError,
    records::Record,
    sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions},
};

/// The largest record or chunk (compressed or not) a file of `file_len` bytes may hold: 256
/// times the whole file, at least 16 MiB and at most 2 GiB.
pub fn record_limit(file_len: usize) -> usize {
    file_len.saturating_mul(256).clamp(16 << 20, 2 << 30)
}

/// One message: its channel's topic, its log time and its payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicMessage {
    /// The topic of its channel.
    pub topic: String,
    /// Its log time, nanoseconds (the writer's clock).
    pub log_time: u64,
    /// The payload.
    pub data: Vec<u8>,
}

/// The messages of an MCAP file's bytes, in file order, read under [`record_limit`].
pub struct BoundedMessages<'a> {
    unread: &'a [u8],
    reader: LinearReader,
    topics: HashMap<u16, String>,
}

impl<'a> BoundedMessages<'a> {
    /// The messages of `bytes` (the MCAP magic checked at both ends).
    pub fn new(bytes: &'a [u8]) -> Self {
        Self {
            unread: bytes,
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default()
                    .with_record_length_limit(record_limit(bytes.len()))
                    .with_validate_chunk_crcs(true)
                    .with_prevalidate_chunk_crcs(true),
            ),
            topics: HashMap::new(),
        }
    }
}

impl Iterator for BoundedMessages<'_> {
    type Item = Result<TopicMessage, McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        let Self {
            unread,
            reader,
            topics,
        } = self;
        while let Some(event) = reader.next_event() {
            let (opcode, data) = match event {
                Err(e) => return Some(Err(e)),
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let len = need.min(unread.len());
                    reader.insert(len).copy_from_slice(&unread[..len]);
                    reader.notify_read(len);
                    *unread = &unread[len..];
                    continue;
                }
                Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
            };
            match mcap::parse_record(opcode, data) {
                Err(e) => return Some(Err(e)),
                Ok(Record::Channel(channel)) => {
                    topics.insert(channel.id, channel.topic);
                }
                Ok(Record::Message { header, data }) => {
                    let Some(topic) = topics.get(&header.channel_id) else {
                        return Some(Err(McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        )));
                    };
                    return Some(Ok(TopicMessage {
                        topic: topic.clone(),
                        log_time: header.log_time,
                        data: data.into_owned(),
                    }));
                }
                Ok(_) => {}
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An MCAP file of `messages` on topic `/t`, zstd chunks.
    fn file(messages: &[&[u8]]) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .create(&mut out)
                .expect("writer");
            let channel = w
                .add_channel(0, "/t", "raw", &Default::default())
                .expect("channel");
            for (i, m) in messages.iter().enumerate() {
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: channel,
                        sequence: i as u32,
                        log_time: i as u64,
                        publish_time: i as u64,
                    },
                    m,
                )
                .expect("write");
            }
            w.finish().expect("finish");
        }
        out.into_inner()
    }

    #[test]
    fn messages_come_back_in_order_with_their_topic() {
        let bytes = file(&[b"one", b"two"]);
        let got: Vec<_> = BoundedMessages::new(&bytes)
            .collect::<Result<_, _>>()
            .expect("read");
        assert_eq!(got.len(), 2);
        assert_eq!(
            (got[0].topic.as_str(), got[1].data.as_slice()),
            ("/t", &b"two"[..])
        );
    }

    #[test]
    fn a_chunk_claiming_a_huge_uncompressed_size_is_an_error_not_an_allocation() {
        let mut bytes = file(&[&[7u8; 1000]]);
        // Walk the records after the 8-byte magic (opcode u8, length u64, body) to the chunk
        // (opcode 0x06), whose body starts with message start and end times (u64 each), then
        // the uncompressed size (u64).
        let mut at = 8;
        while bytes[at] != 0x06 {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes"));
            at += 9 + len as usize;
        }
        at += 9 + 16;
        bytes[at..at + 8].copy_from_slice(&0x6464_6464_6464_6464u64.to_le_bytes());
        let result: Result<Vec<_>, _> = BoundedMessages::new(&bytes).collect();
        assert!(result.is_err(), "{result:?}");
    }
}
