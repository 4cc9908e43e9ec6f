"""The world model a task, a guidance form and a model kind make up."""
