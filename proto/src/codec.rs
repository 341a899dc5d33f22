//! The protobuf codec of the generated client and server: prost's, except that a message that
//! does not decode becomes a `Status` that carries the `prost::DecodeError` as its source, so
//! receivers classify it by type ([`is_decode_error`]) rather than by the status message's text.

use std::marker::PhantomData;
use std::sync::Arc;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::ProstEncoder;

/// prost's encoding with [`TypedDecoder`] for decoding.
#[derive(Debug, Clone)]
pub struct TypedCodec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for TypedCodec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> Codec for TypedCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = TypedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        TypedDecoder::default()
    }
}

/// Decodes `U` with prost; a failure is INTERNAL (as gRPC's status-code table and prost's own
/// codec say) with the `DecodeError` attached as the source.
#[derive(Debug, Clone)]
pub struct TypedDecoder<U> {
    _pd: PhantomData<U>,
}

impl<U> Default for TypedDecoder<U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<U: Message + Default> Decoder for TypedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        U::decode(buf).map(Some).map_err(|error| {
            let mut status = Status::internal(format!("the message does not decode: {error}"));
            status.set_source(Arc::new(error));
            status
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

/// Whether `status` is a message that did not decode ([`TypedDecoder`]'s error).
pub fn is_decode_error(status: &Status) -> bool {
    std::error::Error::source(status).is_some_and(|source| source.is::<prost::DecodeError>())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decode_error_is_told_apart_by_type() {
        let mut status = Status::internal("decode it is not");
        assert!(!is_decode_error(&status), "the text alone does not make one");
        let error = crate::v1::BatchAck::decode(&[0xff_u8, 0xff][..]).expect_err("garbage");
        status.set_source(Arc::new(error));
        assert!(is_decode_error(&status));
    }
}
