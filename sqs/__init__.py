"""sqs: query-based splatting pre-training (SQS) for sparse perception models, as a DAG on Ray."""

__version__ = "0.1.0"
